"""`hil campaign SPEC.toml --out DIR`: fault, latency, parameter and seed sweeps.

A campaign spec (``hil/campaigns/*.toml``, or any path) has one ``[campaign]`` table and one or more
``[[sweep]]`` tables. Each sweep is the product of its axes (scenario, controller, observer, fault,
fault scale, delay, jitter, controller-inertia scale, seed); the campaign is the union of its
sweeps. Every grid point is one closed-loop run (:class:`hil.sim.batch.BatchCase`).

The runs are split into vectorised batches (:mod:`hil.sim.batch`), sized for the workers, and the
batches are scheduled on Dask: a ``LocalCluster`` on this machine (127.0.0.1, one single-threaded
process per worker) by default, or an existing cluster with ``--scheduler ADDRESS``. Each finished
batch is written to ``DIR/batches/<id>.json`` at once (``id`` is a hash of its cases, scenario
contents included), so an interrupted campaign run again with the same ``DIR`` computes only the
batches that have no file. At the end: ``DIR/results.csv`` (one row per run, grid order),
``DIR/campaign.json`` (what ran, where, how fast) and ``DIR/report.md`` with its figures.

The fault axis names a fault set: ``"scenario"`` (the scenario's own segments), ``"none"``, or a
``[faults.NAME]`` table of the spec. ``fault_scale`` scales a set's departure from health: each
segment's ``1 - eta`` and its bias amplitude and offset are multiplied by it (``eta`` kept in
[0, 1]). ``inertia_scale`` multiplies the controller's ``Ip`` (the plant keeps its own). The seed
drives the disturbance noise and the link jitter.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

from annotated_types import Ge, Gt, Interval, Len
from pydantic import ConfigDict

from hil.config.controllers import anchored, resolve_controller
from hil.config.limits import MAX_DURATION_S, MAX_RUNS
from hil.config.loading import PACKAGE_DIR, ConfigError, data_file, load, validate
from hil.config.scenario import ControllerName, Scenario, load_scenario, step_count_problem
from hil.core.faults import FaultSegment
from hil.core.netem import NetemError
from hil.sim.batch import BatchCase, BatchSimulator, batch_key, compiled, general_link, run_cost
from hil.sim.link import command_link_text
from hil.sim.metrics import MetricName, keeps_bound

if TYPE_CHECKING:  # imported where used: planning a campaign needs no cluster
    from dask.distributed import Client

CAMPAIGN_DIR = PACKAGE_DIR / "campaigns"
_STRICT = ConfigDict(extra="forbid", strict=True)

DEFAULT_METRICS: list[MetricName] = [
    "rms_error_after_tf_rad",
    "peak_error_after_onset_rad",
    "final_error_rad",
    "time_outside_bound_s",
    "breach_steps",
    "peak_torque_Nm",
    "finite",
]
AXES = (
    "scenario",
    "controller",
    "observer",
    "fault",
    "fault_scale",
    "delay_ms",
    "jitter_ms",
    "netem",
    "inertia_scale",
    "seed",
)


@dataclass(frozen=True)
class SeedRange:
    __pydantic_config__ = _STRICT
    first: Annotated[int, Ge(0)]
    count: Annotated[int, Ge(1)]  # at most MAX_RUNS runs in all: load_spec counts them


@dataclass(frozen=True)
class Sweep:
    """One grid: the product of its axes."""

    __pydantic_config__ = _STRICT
    name: str
    scenario: Annotated[list[str], Len(1, 100)]
    # the paper's laws and users' laws (hil.config.controllers): a user's takes the parameters of
    # the scenario's [controller] table, when it names that law
    controller: Annotated[list[ControllerName], Len(1, 16)] = field(default_factory=lambda: ["fpbsmc"])
    observer: Annotated[list[bool], Len(1, 2)] = field(default_factory=lambda: [True])
    fault: Annotated[list[str], Len(1, 100)] = field(default_factory=lambda: ["scenario"])
    fault_scale: Annotated[list[Annotated[float, Ge(0)]], Len(1, 1000)] = field(default_factory=lambda: [1.0])
    delay_ms: Annotated[list[Annotated[float, Ge(0)]], Len(1, 1000)] = field(default_factory=lambda: [0.0])
    jitter_ms: Annotated[list[Annotated[float, Ge(0)]], Len(1, 1000)] = field(default_factory=lambda: [0.0])
    # any other netem options of the command link, e.g. "loss 5% 25%" ("" for none; see hil/core/netem.py)
    netem: Annotated[list[str], Len(1, 1000)] = field(default_factory=lambda: [""])
    inertia_scale: Annotated[list[Annotated[float, Gt(0)]], Len(1, 1000)] = field(
        default_factory=lambda: [1.0]
    )
    seed: Annotated[list[Annotated[int, Ge(0)]], Len(1, 100000)] | SeedRange = field(
        default_factory=lambda: [1]
    )
    # overrides the scenarios' durations
    duration_s: Annotated[float, Interval(gt=0, le=MAX_DURATION_S)] | None = None
    # any scenario field by its dotted path, e.g. "servo.bandwidth_hz" = [20.0, 40.0]: one more axis
    # each (a missing table such as [servo] is created with its defaults)
    set: dict[str, Annotated[list, Len(1, 1000)]] = field(default_factory=dict)

    @property
    def run_count(self) -> int:
        """How many runs the grid has: the product of its axes' lengths (nothing is built)."""
        seeds = self.seed.count if isinstance(self.seed, SeedRange) else len(self.seed)
        axes: list[Sequence[object]] = [
            self.scenario, self.controller, self.observer, self.fault, self.fault_scale, self.delay_ms,
            self.jitter_ms, self.netem, self.inertia_scale, *self.set.values(),
        ]  # fmt: skip
        count = seeds
        for axis in axes:
            count *= len(axis)
        return count

    @property
    def seeds(self) -> list[int]:
        if isinstance(self.seed, SeedRange):
            return list(range(self.seed.first, self.seed.first + self.seed.count))
        return list(self.seed)


@dataclass(frozen=True)
class FaultSet:
    __pydantic_config__ = _STRICT
    segments: list[FaultSegment]


@dataclass(frozen=True)
class CampaignInfo:
    __pydantic_config__ = _STRICT
    name: str
    title: str = ""
    metrics: Annotated[list[MetricName], Len(1, 20)] = field(default_factory=lambda: list(DEFAULT_METRICS))
    batch_size: Annotated[int, Ge(0)] = 0  # runs per batch; 0 = sized for the workers (plan_batches)
    workers: Annotated[int, Ge(0)] = 0  # LocalCluster workers; 0 = one per CPU


@dataclass(frozen=True)
class CampaignSpec:
    __pydantic_config__ = _STRICT
    campaign: CampaignInfo
    sweep: Annotated[list[Sweep], Len(1, 100)]
    faults: dict[str, FaultSet] = field(default_factory=dict)
    source_path: str = ""


@dataclass(frozen=True)
class Run:
    """One grid point: its axis values (the first columns of the table) and its case."""

    sweep: str
    values: dict
    case: BatchCase

    @property
    def run_id(self) -> str:
        """A hash of what the run computes (not of where its files are): the sweep, the axis
        values and the case with its scenario's contents."""
        case = replace(self.case, scenario=replace(self.case.scenario, source_path=""))
        text = json.dumps([self.sweep, self.values], sort_keys=True) + repr(case)
        return hashlib.sha1(text.encode()).hexdigest()[:16]


# --- the spec ----------------------------------------------------------------------------------


def _check_controllers(path: Path, spec: CampaignSpec) -> None:
    """Every sweep's controllers resolve, with each of its scenarios' ``[controller]`` tables: a
    paper's law, or a user's law that imports and whose parameters check (hil.config.controllers)."""
    for i, sweep in enumerate(spec.sweep):
        tables = []
        for name in sweep.scenario:
            try:
                tables.append(load_scenario(_scenario_reference(path, name)).controller)
            except ConfigError:
                continue  # named with its field by load_spec's scenario check
        for j, controller in enumerate(sweep.controller):
            for table in tables or [None]:
                resolve_controller(
                    anchored(controller, path.parent), table, str(path), f"sweep.{i}.controller.{j}"
                )


def law_label(name: str) -> str:
    """A controller as rows and reports show it: the name the user gave; a law named by an absolute
    ``/path/to/law.py:Class`` (a machine's own directories say nothing of the law) as ``law.py:Class``."""
    module, sep, attribute = name.partition(":")
    if sep and module.endswith(".py") and Path(module).is_absolute():
        return f"{Path(module).name}:{attribute}"
    return name


def load_spec(name_or_path: str | Path) -> CampaignSpec:
    """Load and check a campaign spec; every error names the file, the field and the reason."""
    path = data_file(name_or_path, CAMPAIGN_DIR)
    # a law named as file.py:Class is found from the campaign's directory when it runs (expand); the
    # spec keeps the name the user gave, which the rows and the report show (law_label)
    spec = replace(load(path, CampaignSpec), source_path=str(path))
    runs = [sweep.run_count for sweep in spec.sweep]  # refused before a single run is built
    if sum(runs) > MAX_RUNS:
        i = max(range(len(runs)), key=runs.__getitem__)
        raise ConfigError(
            path,
            f"sweep.{i}" if len(runs) > 1 else "sweep",
            f"{sum(runs):,} runs (sweep {spec.sweep[i].name!r}: {runs[i]:,}); a campaign has at most "
            f"{MAX_RUNS:,} (hil/config/limits.py)",
        )
    _check_controllers(path, spec)
    names = [s.name for s in spec.sweep]
    for i, name in enumerate(names):
        if names.index(name) != i:
            raise ConfigError(path, f"sweep.{i}.name", f"sweep name {name!r} is used twice")
    for name, fault_set in spec.faults.items():
        starts = [s.start_s for s in fault_set.segments]
        if starts != sorted(starts):
            raise ConfigError(path, f"faults.{name}.segments", "segments must be in order of start_s")
        if name in ("scenario", "none"):
            raise ConfigError(path, f"faults.{name}", f"{name!r} is a built-in fault set name")
    for i, sweep in enumerate(spec.sweep):
        for j, scenario in enumerate(sweep.scenario):
            try:
                loaded = load_scenario(_scenario_reference(path, scenario))
            except ConfigError as exc:
                raise ConfigError(
                    path, f"sweep.{i}.scenario.{j}", f"cannot load {scenario!r}: {exc}"
                ) from None
            problem = sweep.duration_s and step_count_problem(sweep.duration_s, loaded.scenario.step_s)
            if problem:
                raise ConfigError(path, f"sweep.{i}.duration_s", f"for {scenario!r}: {problem}")
        for j, fault in enumerate(sweep.fault):
            if fault not in ("scenario", "none") and fault not in spec.faults:
                known = ["scenario", "none", *sorted(spec.faults)]
                raise ConfigError(
                    path, f"sweep.{i}.fault.{j}", f"unknown fault set {fault!r}; known: {known}"
                )
        for j, text in enumerate(sweep.netem):
            for delay, jitter in itertools.product(sweep.delay_ms, sweep.jitter_ms):
                try:
                    command_link_text(delay, jitter, text)
                except NetemError as exc:
                    raise ConfigError(path, f"sweep.{i}.netem.{j}", str(exc)) from None
        for key, values in sweep.set.items():
            if key.split(".")[0] in ("scenario", "faults") and key not in SETTABLE_SCENARIO_INFO:
                raise ConfigError(
                    path,
                    f"sweep.{i}.set.{key}",
                    "faults and seeds have their own axes (fault, fault_scale, seed)",
                )
            for scenario in sweep.scenario:
                base = load_scenario(_scenario_reference(path, scenario))
                for j, value in enumerate(values):
                    with_setting(base, {key: value}, path, f"sweep.{i}.set.{key}.{j}")
    return spec


# [scenario] fields a sweep may set (the others are axes of their own or fixed per batch)
SETTABLE_SCENARIO_INFO = {
    "scenario.compensation",
    "scenario.torque_limit_Nm",
    "scenario.actuation_delay_steps",
    "scenario.control_axes",
}


def with_setting(sc: Scenario, settings: dict, spec_file: Path, where: str) -> Scenario:
    """``sc`` with each dotted-path field of ``settings`` replaced, checked as a scenario file is;
    an error names the spec file, ``where`` and the scenario's own field and reason."""
    if not settings:
        return sc
    data = asdict(sc)
    for key, value in settings.items():
        node = data
        parts = key.split(".")
        for part in parts[:-1]:
            if node.get(part) is None:
                node[part] = {}
            node = node[part]
            if not isinstance(node, dict):
                raise ConfigError(spec_file, where, f"{key!r}: {part!r} is not a table")
        node[parts[-1]] = value
    try:
        return validate(spec_file, data, Scenario)
    except ConfigError as exc:
        raise ConfigError(spec_file, where, f"scenario field '{exc.field}': {exc.reason}") from None


def _scenario_reference(spec_file: Path, scenario: str) -> str | Path:
    """A scenario name, or a ``.toml`` path relative to the spec file."""
    if scenario.endswith(".toml"):
        path = Path(scenario)
        return path if path.is_absolute() else spec_file.parent / path
    return scenario


def scaled_faults(segments: Iterable[FaultSegment], scale: float) -> list[FaultSegment]:
    """Each segment's departure from health times ``scale`` (``eta`` kept in [0, 1])."""
    return [
        replace(
            s,
            efficiency=min(1.0, max(0.0, 1.0 - scale * (1.0 - s.efficiency))),
            bias_amplitude_Nm=scale * s.bias_amplitude_Nm,
            bias_offset_Nm=scale * s.bias_offset_Nm,
        )
        for s in segments
    ]


def expand(spec: CampaignSpec) -> list[Run]:
    """Every run of the campaign, sweep by sweep, in the order of the axes."""
    path = Path(spec.source_path)
    cache: dict = {}
    runs = []
    for sweep in spec.sweep:
        keys = list(sweep.set)
        grid = itertools.product(
            sweep.scenario,
            sweep.controller,
            sweep.observer,
            sweep.fault,
            sweep.fault_scale,
            sweep.delay_ms,
            sweep.jitter_ms,
            sweep.netem,
            sweep.inertia_scale,
            *sweep.set.values(),
            sweep.seeds,
        )
        for point in grid:
            fixed, settings = (
                point[: len(AXES) - 1] + point[-1:],
                dict(zip(keys, point[len(AXES) - 1 : -1], strict=True)),
            )
            values = dict(zip(AXES, fixed, strict=True))
            name = values["scenario"]
            setting_key = (name, json.dumps(settings, sort_keys=True))
            if setting_key not in cache:
                if name not in cache:
                    cache[name] = load_scenario(_scenario_reference(path, name))
                cache[setting_key] = with_setting(cache[name], settings, path, f"sweep {sweep.name!r}")
            sc = cache[setting_key]
            if sweep.duration_s:
                sc = sc.with_duration(sweep.duration_s)
            fault = values["fault"]
            segments = (
                list(sc.faults)
                if fault == "scenario"
                else ([] if fault == "none" else list(spec.faults[fault].segments))
            )
            sc = replace(
                sc,
                faults=scaled_faults(segments, values["fault_scale"]),
                plant=replace(
                    sc.plant,
                    controller_inertia_scale=sc.plant.controller_inertia_scale * values["inertia_scale"],
                ),
            ).with_seed(values["seed"])
            values["scenario"] = sc.scenario.name
            case = BatchCase(
                sc,
                anchored(values["controller"], path.parent),
                values["observer"],
                values["delay_ms"],
                values["jitter_ms"],
                netem=values["netem"],
            )
            values["controller"] = law_label(values["controller"])
            values["netem"] = values["netem"].strip() or "none"
            values["smdo"] = values.pop("observer")
            values.update(settings)
            runs.append(Run(sweep.name, values, case))
    return runs


# --- batches -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Batch:
    batch_id: str
    runs: list[Run]


def plan_batches(runs: list[Run], batch_size: int, workers: int) -> list[Batch]:
    """Group runs that can share a batch (same step, duration, plant) and cut each group into
    batches of ``batch_size`` runs. With 0, each group is cut into at least four batches per worker
    (at most 128 runs each), so that a small but costly group (9-DOF runs) still spreads. Runs
    with a general netem link (drawn step by step, several times the cost) form groups of their
    own, so that they spread too instead of filling the last batches of their group; so do the
    runs of users' laws (the scalar fallback of :class:`hil.sim.batch.BatchSimulator`)."""
    groups: dict[tuple, list[Run]] = {}
    for run in runs:
        key = (batch_key(run.case), general_link(run.case), compiled(run.case))  # users' laws: scalar
        groups.setdefault(key, []).append(run)
    batches = []
    for group in groups.values():
        size = (
            batch_size if batch_size > 0 else min(128, max(1, math.ceil(len(group) / (4 * max(1, workers)))))
        )
        for start in range(0, len(group), size):
            members = group[start : start + size]
            digest = hashlib.sha1("".join(r.run_id for r in members).encode()).hexdigest()[:16]
            batches.append(Batch(digest, members))
    return batches


def _plan(
    spec: CampaignSpec, out: Path, workers: int | None, batch_size: int | None
) -> tuple[int, list[Run], list[Batch], set[str]]:
    """``(workers, runs, batches, ids of the batches out already holds)`` of a campaign."""
    info = spec.campaign
    workers = workers or info.workers or os.cpu_count() or 1
    runs = expand(spec)
    batches = plan_batches(runs, batch_size if batch_size is not None else info.batch_size, workers)
    done = {b.batch_id for b in batches if (out / "batches" / f"{b.batch_id}.json").exists()}
    return workers, runs, batches, done


def describe_plan(spec: CampaignSpec, out: Path, workers: int | None, batch_size: int | None) -> str:
    """What ``hil campaign`` would run: per sweep its runs and simulated time, the batches, and how
    many of them ``out`` already holds."""
    info = spec.campaign
    _, runs, batches, done = _plan(spec, Path(out), workers, batch_size)
    lines = [
        f"campaign {info.name}: {len(runs)} runs, {len(batches)} batches, {len(done)} already done in {out}"
    ]
    for sweep in spec.sweep:
        mine = [r for r in runs if r.sweep == sweep.name]
        simulated = sum(r.case.scenario.scenario.duration_s for r in mine)
        plants = sorted({r.case.scenario.plant.model for r in mine})
        lines.append(
            f"  sweep {sweep.name}: {len(mine)} runs, {simulated:g} simulated s, plant {', '.join(plants)}"
        )
    return "\n".join(lines)


def run_batch_task(cases: list[BatchCase]) -> dict:
    """Run one batch (on a Dask worker); return its metrics, wall time and simulated time."""
    started = time.perf_counter()
    result = BatchSimulator(cases).run()
    wall = time.perf_counter() - started
    simulated = sum(c.scenario.scenario.duration_s for c in cases)
    return {
        "metrics": result.metrics,
        "wall_s": wall,
        "simulated_s": simulated,
        "pid": os.getpid(),
        "fallback": result.fallback,  # users' laws: run by the scalar simulator, with its speed
    }


def rows_of(batch: Batch, outcome: dict, metric_names: Sequence[str]) -> list[dict]:
    rows = []
    for run, metrics in zip(batch.runs, outcome["metrics"], strict=True):
        row = {"sweep": run.sweep, "run_id": run.run_id, **run.values}
        for name in metric_names:
            row[name] = metrics[name]
        row["keeps_bound"] = keeps_bound(metrics)
        if "law_failure" in metrics:  # a user's law failed in this run (hil.sim.metrics.failed_run_metrics)
            row["law_failure"] = "{kind}: {message}".format(**metrics["law_failure"])
        rows.append(row)
    return rows


# --- running -----------------------------------------------------------------------------------


class CampaignInterrupted(RuntimeError):
    """Stopped before every batch finished (Ctrl-C); the finished ones are on disk."""


class CampaignFailed(RuntimeError):
    """Some batches raised; the finished ones are on disk."""


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def _workers_gone(client: Client, seen: set[int]) -> list[int]:
    """The worker pids in ``seen`` that are no longer among the cluster's workers."""
    try:
        alive = set(client.run(os.getpid, wait=True).values())
    except Exception:
        return []
    return sorted(seen - alive)


def run_campaign(
    spec: CampaignSpec,
    out: Path,
    scheduler: str | None = None,
    workers: int | None = None,
    batch_size: int | None = None,
    progress: bool = True,
    stop_after_batches: int | None = None,
    log: Callable[[str], object] = print,
) -> dict:
    """Run (or resume) a campaign into ``out``; return the manifest of ``campaign.json``.

    ``stop_after_batches`` ends the run after that many newly computed batches, as an interruption
    would (for tests); the finished batches stay on disk for the next run.
    """
    from hil.studies.cluster import connect

    out = Path(out)
    (out / "batches").mkdir(parents=True, exist_ok=True)
    info = spec.campaign
    cluster = None
    if scheduler and workers is None and not (batch_size or info.batch_size):
        # batches sized for the cluster's worker threads, not for this machine's CPUs
        cluster = connect(scheduler, 0, log)
        workers = max(1, cluster.threads())
    workers, runs, batches, done = _plan(spec, out, workers, batch_size)
    pending = [b for b in batches if b.batch_id not in done]
    metric_names = list(info.metrics)
    log(
        f"campaign {info.name}: {len(runs)} runs in {len(batches)} batches; "
        f"{len(done)} batches already done in {out}, {len(pending)} to run"
    )
    started = time.perf_counter()
    computed: list[str] = []
    records: list[dict] = []
    lost: list[int] = []
    worker_wall = 0.0
    simulated = 0.0
    where = scheduler or f"LocalCluster, {workers} worker(s) on 127.0.0.1"
    interrupted = False
    failed: dict[str, str] = {}
    if pending:
        from dask.distributed import as_completed
        from tqdm import tqdm

        cluster = cluster or connect(scheduler, workers, log)
        client = cluster.client
        bar = tqdm(
            total=len(runs),
            initial=len(runs) - sum(len(b.runs) for b in pending),
            unit="run",
            desc=info.name,
            disable=not progress,
            smoothing=0.1,
        )
        try:
            by_key, submitted = {}, []
            for batch in pending:
                future = client.submit(
                    run_batch_task,
                    [r.case for r in batch.runs],
                    key=f"batch-{batch.batch_id}",
                    pure=False,
                    priority=round(sum(run_cost(r.case) for r in batch.runs)),  # costliest first
                )
                by_key[future.key] = batch
                submitted.append(future)
            futures = as_completed(submitted)
            del submitted  # as_completed holds the futures now: each is let go once handled
            for future in futures:
                batch = by_key[future.key]
                try:
                    outcome = future.result()
                except Exception as exc:  # a batch that raised, or whose worker died too often
                    failed[batch.batch_id] = f"{type(exc).__name__}: {exc}"
                    log(f"batch {batch.batch_id} failed: {failed[batch.batch_id]}")
                    bar.update(len(batch.runs))
                    continue
                if outcome.get("fallback"):
                    log(f"batch {batch.batch_id}: {outcome['fallback']['line']}")
                record = {
                    "batch_id": batch.batch_id,
                    "rows": rows_of(batch, outcome, metric_names),
                    "wall_s": outcome["wall_s"],
                    "simulated_s": outcome["simulated_s"],
                    "worker_pid": outcome["pid"],
                }
                _write_atomic(out / "batches" / f"{batch.batch_id}.json", json.dumps(record))
                records.append(record)
                computed.append(batch.batch_id)
                worker_wall += outcome["wall_s"]
                simulated += outcome["simulated_s"]
                bar.update(len(batch.runs))
                if stop_after_batches is not None and len(computed) >= stop_after_batches:
                    interrupted = True
                    break
        except KeyboardInterrupt:
            interrupted = True
        finally:
            bar.close()
            lost = _workers_gone(client, {r["worker_pid"] for r in records})
            cluster.close()
            cluster = None
    if cluster is not None:  # connected to size the batches, and nothing was left to run
        cluster.close()
    wall = time.perf_counter() - started
    manifest = {
        "campaign": info.name,
        "spec": _shown_path(spec.source_path),
        "runs": len(runs),
        "batches": len(batches),
        "batches_reused": len(done),
        "batches_computed": len(computed),
        "computed_ids": computed,
        "where": where,
        "workers": None if scheduler else workers,
        "wall_s": wall,
        "worker_wall_s": worker_wall,
        "simulated_s_computed": simulated,
        "aggregate_speed_x": simulated / wall if wall > 0 and simulated else None,
        "failed": failed,
        "workers_lost": lost,  # pids that computed batches and were gone at the end
        "complete": not interrupted and not failed,
    }
    if lost:
        log(
            f"{len(lost)} worker(s) died or left during the campaign (pid {', '.join(map(str, lost))}); "
            "Dask ran their unfinished batches again on the others"
        )
    if interrupted:
        finished = len(done) + len(computed)
        log(
            f"interrupted: {finished} of {len(batches)} batches are done; "
            "run the same command again to resume"
        )
        _write_atomic(out / "campaign.json", json.dumps(manifest, indent=2))
        raise CampaignInterrupted(f"{finished} of {len(batches)} batches done")
    if failed:
        _write_atomic(out / "campaign.json", json.dumps(manifest, indent=2))
        raise CampaignFailed(
            f"{len(failed)} of {len(batches)} batches failed (listed in {out / 'campaign.json'}); "
            "the others are kept, and the same command runs the failed ones again"
        )
    rows = []
    for batch in batches:
        rows.extend(json.loads((out / "batches" / f"{batch.batch_id}.json").read_text())["rows"])
    order = {r.run_id: i for i, r in enumerate(runs)}
    rows.sort(key=lambda r: order[r["run_id"]])
    write_table(rows, out / "results.csv")
    from hil.studies.campaign_report import write_report

    manifest["report"] = str(out / "report.md")
    _write_atomic(out / "campaign.json", json.dumps(manifest, indent=2))
    write_report(spec, rows, manifest, out)
    log(
        f"{len(runs)} runs; {len(computed)} batches computed in {wall:.1f} s "
        f"({manifest['aggregate_speed_x'] or 0:.0f}x real time in aggregate); table {out / 'results.csv'}; "
        f"report {out / 'report.md'}"
    )
    return manifest


def _shown_path(path: str) -> str:
    """A path relative to the working directory when it lies below it (reports stay portable)."""
    try:
        return str(Path(path).resolve().relative_to(Path.cwd()))
    except ValueError:
        return path


def write_table(rows: list[dict], path: Path) -> None:
    """``rows`` as CSV (the union of their columns: sweeps may set other fields), written atomically."""
    import csv
    import io

    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=list(dict.fromkeys(k for row in rows for k in row)), restval="")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if v is None else v) for k, v in row.items()})
    _write_atomic(path, text.getvalue())


def read_table(path: Path) -> list[dict]:
    """``results.csv`` back as rows with numbers, booleans and empty cells as None."""
    import csv

    def value(text: str) -> bool | int | float | str | None:
        if text == "":
            return None
        if text in ("True", "False"):
            return text == "True"
        try:
            number = float(text)
        except ValueError:
            return text
        return int(number) if number.is_integer() and "." not in text and "e" not in text else number

    text_columns = {"sweep", "run_id", "scenario", "controller", "fault", "netem"}
    with open(path, newline="") as f:
        return [
            {k: v if k in text_columns else value(v) for k, v in row.items()} for row in csv.DictReader(f)
        ]
