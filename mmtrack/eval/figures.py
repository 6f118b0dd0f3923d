"""The experiment's figures: error against distance and against velocity, and the paper's box plots."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mmtrack.errors import need
from mmtrack.eval.metrics import quaternion_angles
from mmtrack.eval.results import SYSTEMS, Condition, TrialResult
from mmtrack.sim.testbed import STATIC_YAWS


def write_figures(rows: list[Condition], out: Path) -> None:
    need("matplotlib", "eval", "the experiment's figures")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"apriltag": "tab:red", "paper": "tab:orange", "mmtrack": "tab:blue"}
    static = [c for c in rows if c.table == "static"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for system in SYSTEMS:
        for yaw, style in zip(STATIC_YAWS, ("-", "--", ":"), strict=True):
            cs = [c for c in static if c.key["a_rad"] == yaw]
            d = [c.key["d_m"] for c in cs]
            p = [c.row(system).get("p_rmse_cm", np.nan) for c in cs]
            q = [c.row(system).get("q_err", np.nan) for c in cs]
            axes[0].plot(d, p, style, marker="o", color=colours[system], label=f"{system}, a={yaw}")
            axes[1].plot(d, q, style, marker="o", color=colours[system])
    axes[0].set(xlabel="distance (m)", ylabel="p_rmse (cm)", yscale="log", title="static: error vs distance and angle")
    axes[1].set(xlabel="distance (m)", ylabel="q_err (rad)", yscale="log", title="static: rotation error")
    axes[0].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(out / "error_vs_distance.png", dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, kind, unit in ((axes[0], "angular", "rad/s"), (axes[1], "linear", "cm/s")):
        cs = [c for c in rows if c.table == kind]
        for system in SYSTEMS:
            ax.plot([c.key["vel"] for c in cs], [c.row(system).get("p_rmse_cm", np.nan) for c in cs], marker="o",
                    color=colours[system], label=system)
        ax.set(xlabel=f"velocity ({unit})", ylabel="p_rmse (cm)", yscale="log", title=f"{kind} trials")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "error_vs_velocity.png", dpi=120)
    plt.close(fig)

    _write_boxplots(rows, out, colours, plt)


#: what each trial type's boxes are grouped by, and how a group is labelled
_GROUPS = {"static": ("d_m", "distance (m)", "{:.2f}"), "angular": ("vel", "angular velocity (rad/s)", "{:.2f}"),
           "linear": ("vel", "linear velocity (cm/s)", "{:g}")}
_LABELS = {"apriltag": "AprilTag 3", "paper": "the paper's pipeline", "mmtrack": "mmtrack"}


def _write_boxplots(rows: list[Condition], out: Path, colours: dict[str, str], plt) -> None:
    """The paper's box plots: per-trial RMSE, position (cm) and rotation (rad), one panel per trial type.

    A box is one system at one condition (static trials pooled over the servo angles), over its trials'
    RMSEs (one per repetition); the systems sit side by side in each group, coloured as the legend says.
    """
    from matplotlib.patches import Patch

    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5), sharey="row")
    width = 0.8 / len(SYSTEMS)
    for column, (table, (key, xlabel, fmt)) in enumerate(_GROUPS.items()):
        conditions_here = [c for c in rows if c.table == table]
        groups = sorted({c.key[key] for c in conditions_here})
        for row, metric in enumerate(("position", "rotation")):
            ax = axes[row, column]
            for k, system in enumerate(SYSTEMS):
                data, positions = [], []
                for g, value in enumerate(groups):
                    trials = [r for c in conditions_here if c.key[key] == value for r in c.results.get(system, [])
                              if len(r.t)]
                    rmse = [100 * r.p_rmse if metric == "position" else _rotation_rmse(r) for r in trials]
                    if rmse:
                        data.append(rmse)
                        positions.append(g + (k - (len(SYSTEMS) - 1) / 2) * width)
                if data:
                    boxes = ax.boxplot(data, positions=positions, widths=0.9 * width, patch_artist=True,
                                       showfliers=True, flierprops={"markersize": 3})
                    for patch in boxes["boxes"]:
                        patch.set(facecolor=colours[system], alpha=0.85)
                    for median in boxes["medians"]:
                        median.set_color("black")
                    for x, values in zip(positions, data, strict=True):  # the trials themselves (one when --quick)
                        ax.plot(np.full(len(values), x), values, ".", color=colours[system], markersize=4,
                                markeredgecolor="black", markeredgewidth=0.3)
            ax.set_xticks(range(len(groups)), [fmt.format(v) for v in groups], fontsize=9)
            ax.set_yscale("log")
            ax.grid(True, axis="y", which="both", alpha=0.3)
            if row == 0:
                ax.set_title(f"{table} trials", fontsize=11)
            if row == 1:
                ax.set_xlabel(xlabel)
            if column == 0:
                ax.set_ylabel("position RMSE (cm)" if metric == "position" else "rotation RMSE (rad)")
    handles = [Patch(facecolor=colours[s], label=_LABELS[s]) for s in SYSTEMS]
    fig.legend(handles=handles, loc="upper center", ncol=len(SYSTEMS), frameon=False, fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    fig.savefig(out / "boxplots.png", dpi=120)
    plt.close(fig)


def _rotation_rmse(result: TrialResult) -> float:
    """RMS geodesic angle of one trial, radians."""
    return float(np.sqrt(np.mean((2 * quaternion_angles(result.truth_quaternion, result.quaternion)) ** 2)))
