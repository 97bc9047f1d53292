"""The paper's claims (SPEC section 8), each decided from the project's own runs.

Each claim has an id, the paper's text, the rule the project uses to decide it, ``reproduced``
(True/False, or None when the runs it needs are missing) and the numbers. A claim that does not
reproduce is reported as such.

Rules mended after their numbers were seen keep their old rule and its decision beside the new
one (``old``: rule, decision, the reason for the change), so that no change of rule is silent:

- IV-B2-faster measured settling from t = 0, so the transient before the fault decided it; it now
  measures settling after the fault onset (``settling_after_onset_s``).
- IV-B2-final ranked on the last second only, where a controller that made a large excursion just
  after the fault could "win"; it now ranks the RMS error over the whole window after the fault
  onset (``rms_error_after_onset_rad``).
- IV-A1-closed-loop holds whenever the controller tracks on both plants, so it tests the controller,
  not whether the models agree: it is labelled a controller test (``kind``), its rule unchanged.
- IV-B1-all-track first asked only that each controller's final error (max |e| over the last
  second) be below F_Tf, which passed a PBC that swung to 4.8 rad mid-run; its second part (the
  error after Tf never exceeds P0) was added after the IV-B1 numbers were seen. The old rule's
  decision is kept beside the new, like the others.

Every claim in :data:`RULES_SET_AFTER_NUMBERS` has an ``old`` entry.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

INF = math.inf
FAULTS = ("a", "b", "c", "d")
ESTIMATE_TOLERANCE = 0.10  # "accurately": RMS error below 10 % of the RMS fault torque
# the rules set or changed after their numbers were seen (the report says so beside each)
RULES_SET_AFTER_NUMBERS = ("IV-A1-closed-loop", "IV-B1-all-track", "IV-B2-faster", "IV-B2-final")


def _settle(run: dict, key: str = "settling_time_s") -> float:
    """A settling time, never settled counting as infinitely slow."""
    value = run.get(key)
    return INF if value is None else value


class _Runs:
    def __init__(self, runs: list[dict]) -> None:
        self.index = {(r["scenario"], r["controller"], r["smdo"]): r for r in runs}
        self.touched: list[dict] = []  # the runs read since the last claim was decided

    def get(self, scenario: str, controller: str, smdo: bool) -> dict | None:
        run = self.index.get((scenario, controller, smdo))
        if run is not None:
            self.touched.append(run)
        return run

    def require(self, scenario: str, controller: str, smdo: bool) -> dict:
        """A run the caller knows is there (it has checked with :meth:`get`)."""
        run = self.index[(scenario, controller, smdo)]
        self.touched.append(run)
        return run

    def judged(self, claim: dict) -> dict:
        """``claim``, failed if any run of FPBSMC (or of the law in its place) that it read diverged
        or went non-finite (``finite`` false): such a run's numbers say nothing good about the law,
        so no rule may hold on them. A baseline's lost run needs no such rule: its error metrics
        are inf (:data:`hil.sim.metrics.LOST_RUN_METRICS`), so it ranks last and leaves F(t)."""
        lost = sorted(
            {f"{r['scenario']} {r['controller']} smdo={'on' if r['smdo'] else 'off'}" for r in self.touched
             if r["controller"] == "fpbsmc" and not r.get("finite", True)}
        )  # fmt: skip
        self.touched.clear()
        if lost:
            claim["reproduced"] = False
            claim["diverged_runs"] = lost
            if "old" in claim:
                claim["old"]["reproduced"] = False
        return claim


def _claim(
    cid: str,
    text: str,
    rule: str,
    checks: list[tuple[bool, dict]] | None,
    old: tuple[str, list[tuple[bool, dict]] | None, str] | None = None,
    kind: str = "claim",
) -> dict:
    """A decided claim; ``old``: the rule it replaced, that rule's checks, and the reason."""
    claim: dict = {"id": cid, "text": text, "rule": rule, "kind": kind}
    if not checks:
        claim |= {
            "reproduced": None,
            "numbers": [],
            "note": "the runs this claim needs were not part of this report",
        }
    else:
        claim |= {
            "reproduced": all(ok for ok, _ in checks),
            "numbers": [dict(n, holds=ok) for ok, n in checks],
        }
    claim["rule_set_after_numbers"] = cid in RULES_SET_AFTER_NUMBERS
    if old is not None:
        old_rule, old_checks, reason = old
        claim["old"] = {
            "rule": old_rule,
            "reproduced": all(ok for ok, _ in old_checks) if old_checks else None,
            "reason": reason,
        }
    return claim


Check = Callable[..., tuple[bool, dict]]  # (scenario, smdo, *one run per controller) -> (holds, numbers)


def _each(
    runs: _Runs, scenarios: Sequence[str], controllers: Sequence[str], smdos: Sequence[bool], fn: Check
) -> list[tuple[bool, dict]] | None:
    out = []
    for sc in scenarios:
        for smdo in smdos:
            rs = [runs.get(sc, c, smdo) for c in controllers]
            if any(r is None for r in rs):
                return None
            out.append(fn(sc, smdo, *rs))
    return out


def _degradation(runs: _Runs, b2: list[str]) -> list[tuple[bool, dict]] | None:
    checks = []
    for controller in ("bsmc", "pbc"):
        for smdo in (True, False):
            found = [runs.get(sc, controller, smdo) for sc in b2]
            by_fault = [r for r in found if r is not None]
            if len(by_fault) < len(found):
                return None
            rms = {f: r["rms_error_after_tf_rad"] for f, r in zip(FAULTS, by_fault, strict=True)}
            checks.append(
                (rms["d"] > rms["a"], {"controller": controller, "smdo": smdo, "rms_by_fault_rad": rms})
            )
    return checks


def _number(value: float | None) -> float:
    """A metric to rank by: a missing one (None) ranks last."""
    return INF if value is None else value


def evaluate_claims(run_list: list[dict], windows: dict[str, dict] | None = None) -> list[dict]:
    """Decide every claim of SPEC 8 from ``run_list`` (metrics dicts of :mod:`hil.sim.metrics`).

    ``windows`` carries the IV-A2 error maxima before/after the fault onset, computed by the runner.
    """
    runs = _Runs(run_list)
    b2 = [f"iv_b2_fault_{f}" for f in FAULTS]
    claims: list[dict] = []

    def decide(claim: dict) -> None:
        claims.append(runs.judged(claim))

    def compare(key: str, settle: bool = False) -> Check:
        def fn(sc: str, o: bool, f: dict, b: dict, p: dict) -> tuple[bool, dict]:
            value = (lambda r: _settle(r, key)) if settle else (lambda r: _number(r[key]))
            return (
                value(f) < min(value(b), value(p)),
                {"scenario": sc, "smdo": o, "fpbsmc": f[key], "bsmc": b[key], "pbc": p[key]},
            )

        return fn

    model_check = (windows or {}).get("iv_a1_model_check")
    for kind, reading in (
        ("open_loop", "open loop, the paper's wording: the same torque doublet on both models"),
        (
            "closed_loop",
            "CONTROLLER TEST, not a test of the models' agreement (it holds whenever the controller "
            "tracks on both): FPBSMC + SMDO tracking the same reference on both models",
        ),
    ):
        checks = None if model_check is None else [(model_check[kind]["consistent"], dict(model_check[kind]))]
        decide(
            _claim(
                f"IV-A1-{kind.replace('_', '-')}",
                "The yaw outputs of the 9-DOF model and the second-order model remain consistent (Fig. 5).",
                f"{reading}; RMS yaw difference at most 10 % of the second-order model's peak yaw",
                checks,
                None
                if kind == "open_loop"
                else (
                    "the same rule, unlabelled",
                    checks,
                    "it cannot fail while the controller tracks on both plants: a controller test",
                ),
                "claim" if kind == "open_loop" else "controller test",
            )
        )

    a2 = runs.get("iv_a2_fault_model", "smc", False)
    w = (windows or {}).get("iv_a2_fault_model")
    decide(
        _claim(
            "IV-A2-jump",
            "SMC: the tracking error changes abruptly when the actuator fault occurs (Fig. 6).",
            "max |e| over [0.5, 1.0) s is at least 5 times max |e| over [0.3, 0.5) s",
            None
            if (a2 is None or w is None)
            else [
                (
                    w["after"] >= 5 * w["before"],
                    {"max_error_before_rad": w["before"], "max_error_after_rad": w["after"]},
                )
            ],
        )
    )
    decide(
        _claim(
            "IV-A2-fails",
            "SMC fails to track the desired attitude precisely under the fault (Fig. 6).",
            "after Tf the SMC error leaves the prescribed bound F(t) for some time",
            None
            if a2 is None
            else [
                (
                    a2["time_outside_bound_after_tf_s"] > 0,
                    {
                        "time_outside_bound_after_tf_s": a2["time_outside_bound_after_tf_s"],
                        "peak_error_after_onset_rad": a2["peak_error_after_onset_rad"],
                    },
                )
            ],
        )
    )

    b1 = "iv_b1_no_faults"
    trio = ("fpbsmc", "bsmc", "pbc")

    def all_track(excursion_part: bool) -> Check:
        def fn(sc: str, o: bool, *rs: dict) -> tuple[bool, dict]:
            holds = all(
                r["final_error_rad"] < r["settle_band_rad"]
                and (not excursion_part or r["peak_error_after_tf_rad"] < r["P0_rad"])
                for r in rs
            )
            numbers = {f"{c}_final_rad": r["final_error_rad"] for c, r in zip(trio, rs, strict=True)}
            numbers |= {"band_rad": rs[0]["settle_band_rad"]}
            if excursion_part:
                numbers |= {
                    f"{c}_peak_after_tf_rad": r["peak_error_after_tf_rad"]
                    for c, r in zip(trio, rs, strict=True)
                }
            return holds, numbers

        return fn

    decide(
        _claim(
            "IV-B1-all-track",
            "Without faults, FPBSMC, BSMC and PBC all track the sinusoid (Fig. 7).",
            "each controller's final error (max |e| over the last second) is below F_Tf, and its error after Tf never exceeds P0",
            _each(runs, [b1], trio, [False], all_track(True)),
            (
                "each controller's final error (max |e| over the last second) is below F_Tf",
                _each(runs, [b1], trio, [False], all_track(False)),
                "the final error alone passed a PBC that swung to 4.8 rad mid-run at 1 kHz; the part "
                "'its error after Tf never exceeds P0' was added after the IV-B1 numbers were seen",
            ),
        )
    )
    decide(
        _claim(
            "IV-B1-faster",
            "FPBSMC converges faster than BSMC and PBC (Fig. 7b).",
            "FPBSMC's settling time into the F_Tf band is shorter than both baselines'",
            _each(runs, [b1], trio, [False], compare("settling_time_s", settle=True)),
        )
    )
    decide(
        _claim(
            "IV-B1-inside",
            "FPBSMC's tracking error stays inside the prescribed boundary (Fig. 7b).",
            "FPBSMC's time outside F(t) is zero",
            _each(
                runs,
                [b1],
                ["fpbsmc"],
                [False],
                lambda sc, o, f: (
                    f["time_outside_bound_s"] == 0,
                    {"time_outside_bound_s": f["time_outside_bound_s"]},
                ),
            ),
        )
    )
    decide(
        _claim(
            "IV-B1-final",
            "FPBSMC's final error is smaller than BSMC's and PBC's (Fig. 7b).",
            "FPBSMC's final error is below both baselines'",
            _each(runs, [b1], trio, [False], compare("final_error_rad")),
        )
    )

    decide(
        _claim(
            "IV-B2-peak",
            "Under faults (a)-(d), FPBSMC's error peak is smaller than BSMC's and PBC's (Figs. 8-11).",
            "for every fault and SMDO setting, FPBSMC's peak |e| after the fault onset is below both baselines'",
            _each(runs, b2, trio, [True, False], compare("peak_error_after_onset_rad")),
        )
    )
    decide(
        _claim(
            "IV-B2-faster",
            "Under faults, FPBSMC converges faster than BSMC and PBC.",
            "for every fault and SMDO setting, FPBSMC's settling time into the F_Tf band after the fault "
            "onset is the shortest",
            _each(runs, b2, trio, [True, False], compare("settling_after_onset_s", settle=True)),
            (
                "for every fault and SMDO setting, FPBSMC's settling time into the F_Tf band (from t = 0) "
                "is the shortest",
                _each(runs, b2, trio, [True, False], compare("settling_time_s", settle=True)),
                "settling from t = 0 repeats the transient before the fault; the claim is about the fault",
            ),
        )
    )
    decide(
        _claim(
            "IV-B2-final",
            "Under faults, FPBSMC's final error is smaller than BSMC's and PBC's.",
            "for every fault and SMDO setting, FPBSMC's RMS error over the whole window after the fault "
            "onset is below both baselines'",
            _each(runs, b2, trio, [True, False], compare("rms_error_after_onset_rad")),
            (
                "for every fault and SMDO setting, FPBSMC's final error (max |e| over the last second) is "
                "below both baselines'",
                _each(runs, b2, trio, [True, False], compare("final_error_rad")),
                "the last second alone let a controller with a large excursion after the fault rank first",
            ),
        )
    )
    decide(
        _claim(
            "IV-B2-bsmc-leaves",
            "Under fault (a), BSMC's error seriously exceeds the boundary (Fig. 8b).",
            "BSMC spends time outside F(t) under fault (a), with or without SMDO",
            _each(
                runs,
                ["iv_b2_fault_a"],
                ["bsmc"],
                [True, False],
                lambda sc, o, b: (
                    b["time_outside_bound_s"] > 0,
                    {"smdo": o, "time_outside_bound_s": b["time_outside_bound_s"]},
                ),
            ),
        )
    )
    decide(
        _claim(
            "IV-B2-degrade",
            "BSMC and PBC degrade as the faults grow, with or without SMDO (Figs. 9-11).",
            "for BSMC and PBC, with and without SMDO, the RMS error after Tf under (d) exceeds that under (a)",
            _degradation(runs, b2),
        )
    )
    decide(
        _claim(
            "IV-B2-fail-d",
            "Under fault (d), BSMC and PBC fail: the error drastically exceeds the boundary (Fig. 11).",
            "BSMC and PBC, with and without SMDO, spend time outside F(t) after Tf under (d)",
            _each(
                runs,
                ["iv_b2_fault_d"],
                ["bsmc", "pbc"],
                [True, False],
                lambda sc, o, b, p: (
                    b["time_outside_bound_after_tf_s"] > 0 and p["time_outside_bound_after_tf_s"] > 0,
                    {
                        "smdo": o,
                        "bsmc_s": b["time_outside_bound_after_tf_s"],
                        "pbc_s": p["time_outside_bound_after_tf_s"],
                    },
                ),
            ),
        )
    )
    decide(
        _claim(
            "IV-B2-fpbsmc-no-smdo-d",
            "Without SMDO, FPBSMC's error exceeds the boundary under fault (d) (Fig. 11).",
            "FPBSMC without SMDO spends time outside F(t) under (d)",
            _each(
                runs,
                ["iv_b2_fault_d"],
                ["fpbsmc"],
                [False],
                lambda sc, o, f: (
                    f["time_outside_bound_s"] > 0,
                    {"time_outside_bound_s": f["time_outside_bound_s"]},
                ),
            ),
        )
    )
    decide(
        _claim(
            "IV-B2-fpbsmc-smdo-inside",
            "With SMDO, FPBSMC keeps the error inside the boundary under every fault.",
            "FPBSMC + SMDO spends no time outside F(t) under (a), (b), (c) and (d)",
            _each(
                runs,
                b2,
                ["fpbsmc"],
                [True],
                lambda sc, o, f: (
                    f["time_outside_bound_s"] == 0,
                    {"scenario": sc, "time_outside_bound_s": f["time_outside_bound_s"]},
                ),
            ),
        )
    )
    decide(
        _claim(
            "IV-B2-smdo-accurate",
            "SMDO accurately estimates the lumped disturbance torque (Fig. 12).",
            f"FPBSMC + SMDO: RMS(D_hat - D_fault) below {ESTIMATE_TOLERANCE:.0%} of RMS(D_fault) for every fault "
            "(D_fault = D without the white noise, which no observer can follow sample by sample)",
            _each(
                runs,
                b2,
                ["fpbsmc"],
                [True],
                lambda sc, o, f: (
                    f["fault_estimate_relative_error"] is not None
                    and f["fault_estimate_relative_error"] < ESTIMATE_TOLERANCE,
                    {
                        "scenario": sc,
                        "fault_estimate_relative_error": f["fault_estimate_relative_error"],
                        "disturbance_estimate_relative_error": f["disturbance_estimate_relative_error"],
                    },
                ),
            ),
        )
    )
    decide(
        _claim(
            "IV-B2-smdo-lowers",
            "SMDO lowers FPBSMC's steady-state error.",
            "FPBSMC's RMS error after Tf is lower with SMDO than without, for every fault",
            _each(
                runs,
                b2,
                ["fpbsmc"],
                [True],
                lambda sc, o, f: (
                    f["rms_error_after_tf_rad"] < runs.require(sc, "fpbsmc", False)["rms_error_after_tf_rad"],
                    {
                        "scenario": sc,
                        "with_smdo_rad": f["rms_error_after_tf_rad"],
                        "without_smdo_rad": runs.require(sc, "fpbsmc", False)["rms_error_after_tf_rad"],
                    },
                ),
            )
            if all(runs.get(s, "fpbsmc", False) for s in b2)
            else None,
        )
    )
    decide(
        _claim(
            "IV-B3-inside",
            "Chirp under fault (c): FPBSMC + SMDO keeps the error inside the boundary (Fig. 13).",
            "time outside F(t) is zero",
            _each(
                runs,
                ["iv_b3_chirp"],
                ["fpbsmc"],
                [True],
                lambda sc, o, f: (
                    f["time_outside_bound_s"] == 0,
                    {
                        "time_outside_bound_s": f["time_outside_bound_s"],
                        "final_error_rad": f["final_error_rad"],
                    },
                ),
            ),
        )
    )
    decide(
        _claim(
            "IV-B3-estimate",
            "Chirp under fault (c): SMDO estimates the lumped disturbance accurately (Fig. 13c).",
            f"RMS(D_hat - D_fault) below {ESTIMATE_TOLERANCE:.0%} of RMS(D_fault)",
            _each(
                runs,
                ["iv_b3_chirp"],
                ["fpbsmc"],
                [True],
                lambda sc, o, f: (
                    f["fault_estimate_relative_error"] is not None
                    and f["fault_estimate_relative_error"] < ESTIMATE_TOLERANCE,
                    {"fault_estimate_relative_error": f["fault_estimate_relative_error"]},
                ),
            ),
        )
    )
    return claims
