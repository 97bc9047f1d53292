"""The plug-in path's cost in the controller client, against the built-in laws; prints JSON.

The same law, FPBSMC (53) with the SMDO, on IV-B1 (Table I gains, the Python law's defaults), the
same run length, in lockstep (every step computed, none dropped, whatever the load), three ways:

- ``builtin_compiled``: ``--controller fpbsmc``, the compiled stack every `hil run` uses;
- ``builtin_reference``: the same with ``implementation = "reference"``, the Python stack;
- ``plugin``: ``--controller tests/user_laws.py:PaperFpbsmc``, the Python law through the plug-in
  path (``PluginLaw`` in the Python stack): what a user's law costs beyond its own code.

For each: the controller client's control step, wall and CPU time per step, p50 and p99 (us), from
its report (``controller.json``: ``law``). Runs alternate (``--repeats``); the median is reported.

    python bench/bench_user_law.py [--duration 5] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
from pathlib import Path

from hil.bench.launcher import run_bench
from hil.bench.options import BenchOptions

ROOT = Path(__file__).resolve().parents[1]
CASES = {
    "builtin_compiled": "fpbsmc",
    "builtin_reference": "fpbsmc",
    "plugin": f"{ROOT / 'tests' / 'user_laws.py'}:PaperFpbsmc",
}


def _scenario(tmp: Path, implementation: str) -> str:
    path = tmp / f"b1_{implementation}.toml"
    base = ROOT / "hil" / "scenarios" / "iv_b1_no_faults.toml"
    path.write_text(
        f'extends = "{base}"\n[scenario]\nimplementation = "{implementation}"\nobserver = [true]\n'
    )
    return str(path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=5.0)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    samples: dict[str, list[dict]] = {name: [] for name in CASES}
    with tempfile.TemporaryDirectory() as tmp:
        scenarios = {
            "builtin_compiled": _scenario(Path(tmp), "compiled"),
            "builtin_reference": _scenario(Path(tmp), "reference"),
            "plugin": _scenario(Path(tmp), "compiled"),  # a user's law always runs in the Python stack
        }
        for r in range(args.repeats):
            for name, controller in CASES.items():
                out = Path(tmp) / f"{name}-{r}"
                run_bench(
                    BenchOptions(scenario=scenarios[name], duration=args.duration, mode="lockstep",
                                 out=str(out), controller=controller, smdo="on", record=False)
                )  # fmt: skip
                samples[name].append(json.loads((out / "controller.json").read_text())["law"])
    result = {
        name: {
            f"{clock}_{q}": statistics.median(s[f"{clock}_us"][q] for s in runs)
            for clock in ("wall", "cpu")
            for q in ("p50", "p99")
        }
        for name, runs in samples.items()
    }
    result["steps"] = int(round(args.duration * 1000))
    result["repeats"] = args.repeats
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
