"""Figures in the spirit of the paper's Figs. 6-13: response, error inside +-F(t), D_hat against D."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from hil.config.scenario import Scenario
from hil.sim.metrics import prescribed_bounds
from hil.sim.simulator import SimulationResult

LABELS = {"fpbsmc": "FPBSMC", "smc": "SMC", "bsmc": "BSMC", "pbc": "PBC"}
COLORS = {"fpbsmc": "tab:red", "smc": "tab:purple", "bsmc": "tab:blue", "pbc": "tab:green"}


USER_COLORS = ("tab:orange", "tab:brown", "tab:pink", "tab:olive", "tab:cyan")


def _color(controller: str) -> str:
    """A paper's law's colour, or a steady one for a user's law (its name's position in a palette)."""
    return COLORS.get(controller) or USER_COLORS[sum(map(ord, controller)) % len(USER_COLORS)]


def _label(r: SimulationResult) -> str:
    return LABELS.get(r.controller, r.controller) + (" + SMDO" if r.observer else "")


def scenario_figure(scenario: Scenario, results: list[SimulationResult], path: Path) -> Path:
    """Three panels: attitude vs reference; error with the prescribed bounds; D_hat vs true D."""
    axis = int(np.argmax(scenario.axes_mask))
    with_observer = [r for r in results if r.observer]
    rows = 3 if with_observer else 2
    fig, axes = plt.subplots(rows, 1, figsize=(9, 3.0 * rows), sharex=True, constrained_layout=True)
    first = results[0]
    axes[0].plot(first.time, first.reference[:, axis], "k--", lw=1.2, label="desired")
    for r in results:
        style = "-" if r.observer or not with_observer else ":"
        axes[0].plot(r.time, r.attitude[:, axis], style, color=_color(r.controller), lw=1.0, label=_label(r))
    axes[0].set_ylabel("attitude (rad)")
    axes[0].set_title(scenario.scenario.title)
    top = 2.0 * scenario.gains.fpbsmc.P0
    axes[0].set_ylim(first.reference[:, axis].min() - top, first.reference[:, axis].max() + top)
    axes[0].legend(fontsize=7, ncol=4, loc="upper right")

    lower, upper = prescribed_bounds(scenario, first)
    axes[1].plot(first.time, upper[:, axis], "k-", lw=0.8, label="prescribed bound ±F(t)")
    axes[1].plot(first.time, lower[:, axis], "k-", lw=0.8)
    for r in results:
        style = "-" if r.observer or not with_observer else ":"
        axes[1].plot(r.time, r.error[:, axis], style, color=_color(r.controller), lw=0.9, label=_label(r))
    axes[1].set_yscale("symlog", linthresh=scenario.gains.fpbsmc.P_Tf / 10)
    axes[1].set_ylim(-2 * scenario.gains.fpbsmc.P0, 2 * scenario.gains.fpbsmc.P0)
    axes[1].set_ylabel("tracking error (rad, symlog)")
    axes[1].legend(fontsize=7, ncol=4, loc="upper right")

    if with_observer:
        # The paper's Fig. 12 shows the FPBSMC's observer; a diverging baseline would only wreck the scale.
        shown = [r for r in with_observer if r.controller == "fpbsmc"] or with_observer
        for r in shown:
            axes[2].plot(r.time, r.lumped_disturbance[:, axis], color="0.6", lw=0.6)
            axes[2].plot(
                r.time,
                r.disturbance_estimate[:, axis],
                color=_color(r.controller),
                lw=0.9,
                label=f"D_hat ({_label(r)})",
            )
        axes[2].plot([], [], color="0.6", label="true lumped D")
        axes[2].set_ylabel("lumped disturbance (N m)")
        axes[2].legend(fontsize=7, ncol=3, loc="upper right")
    axes[-1].set_xlabel("time (s)")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
