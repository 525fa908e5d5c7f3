"""Figures of the report that are not plan-quality plots: the training curve (paper Figure 4)
and the robot trajectories on the node sphere (paper Figure 5). One color per method across
every figure of the suite (each solver's ``color``)."""

from __future__ import annotations

import io
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import solvers  # noqa: E402, F401  (registers every solver: colors are their metadata)
from ckboo.core.atomic import write_bytes_atomic  # noqa: E402
from ckboo.core.instance import Instance  # noqa: E402
from ckboo.core.registry import (  # noqa: E402
    UnknownSolverError,
    headline_solver,
    solver_class,
    solvers_with_role,
)

UNKNOWN_COLOR = "tab:olive"
# the trainer's baselines (the keys of its summary) and the solvers behind them, colored so
TRAINING_BASELINES = {"random": "random", "heuristic": "heuristic", "expert": "ils"}


def save_figure(fig: plt.Figure, path: Path, dpi: int = 100) -> Path:
    """PNG written atomically (a reader never sees half a figure), then the figure is closed."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    return write_bytes_atomic(path, buf.getvalue())


def method_color(method: str) -> str:
    """The solver's own color (its ``color`` metadata); olive for a name no solver has."""
    try:
        return solver_class(method).color
    except UnknownSolverError:
        return UNKNOWN_COLOR


def plot_training(log: Sequence[Mapping[str, float]], base: Mapping[str, float], path: Path,
                  best_known: float | None = None) -> Path:
    """Mean validation objective of the greedy policy against training time: left, the whole
    range between random's best and worst of 50 (log scale, the paper's view); right, a zoom on
    the DQN beside the heuristic, the demonstrator and the best known (exact) objective."""
    color = {k: method_color(v) for k, v in TRAINING_BASELINES.items()}
    exact_color = method_color(next(iter(solvers_with_role("exact")), ""))
    agent_color = method_color(headline_solver() or "")
    minutes = [float(r["time_s"]) / 60.0 for r in log]
    vals = [float(r["val_mean"]) for r in log]
    right = max(minutes + [1.0])
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.8))
    for k, ax in enumerate(axes):
        if k == 0:
            ax.fill_between([0, right], base["random_best"], base["random_worst"],
                            color=color["random"], alpha=0.25, label="random: best to worst of 50")
            ax.axhline(base["random_mean"], color=color["random"], lw=1, ls=":",
                       label="random: mean of 50")
        ax.axhline(base["heuristic"], color=color["heuristic"], lw=1.5, label="heuristic")
        if "expert" in base:
            ax.axhline(base["expert"], color=color["expert"], lw=1.2, ls="-.",
                       label="demonstrator (ILS, stall 20)")
        if best_known is not None:
            ax.axhline(best_known, color=exact_color, lw=1.5, ls="--",
                       label="best known (long ILS, or CP-SAT where better)")
        ax.plot(minutes, vals, "o-", color=agent_color, ms=3, label="DQN (greedy decoding)")
        switch = next((m for m, r in zip(minutes, log, strict=True) if r.get("phase") == "self-play"), None)
        if switch is not None and switch > 0:
            ax.axvline(switch, color="k", lw=0.8, ls=":", label="pre-training -> self-play")
        ax.set(xlabel="training time (min, 2-core CPU; demonstrations and pre-training first)",
               ylabel="mean objective on the 100 validation instances")
        ax.grid(alpha=0.3, which="both")
    axes[0].set_yscale("log")
    axes[0].set_title("Validation objective during training (paper Figure 4 analog)")
    axes[0].set_ylabel("mean validation objective (log scale; lower is better)")
    lo = min([*vals, base.get("expert", math.inf), best_known or math.inf])
    hi = max(base["heuristic"], max(vals[1:], default=vals[0]) if vals else base["heuristic"])
    axes[1].set_ylim(lo - 0.1 * (hi - lo + 0.1), hi + 0.25 * (hi - lo + 0.1))
    axes[1].set_title("zoom: DQN vs heuristic, demonstrator and best known")
    axes[0].legend(fontsize=8, loc="upper right")
    axes[1].legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    return save_figure(fig, path, dpi=110)


def plot_trajectories(instance: Instance, sequences: Mapping[str, Sequence[int]], path: Path) -> Path:
    """3-D robot paths over the candidate nodes (mm, relative to the isocenter), home included."""
    xyz = instance.coords - instance.isocenter
    fig = plt.figure(figsize=(8, 7))
    ax = fig.add_subplot(projection="3d")
    ax.scatter(*xyz.T, s=8, color="lightgray", label=f"candidate nodes ({instance.n_nodes - 1})")
    ax.scatter(*xyz[instance.home], s=60, marker="*", color="red", label="home (resting node)")
    ax.scatter(0, 0, 0, s=40, marker="x", color="black", label="isocenter")
    for method, seq in sequences.items():
        path_nodes = [instance.home, *seq] + ([instance.home] if instance.return_home else [])
        p = xyz[path_nodes]
        clinical = len(seq) == instance.n_nodes - 1  # the full (reference) path, drawn light
        ax.plot(*p.T, "-o", ms=2 if clinical else 3.5, lw=0.8 if clinical else 2.2,
                color=method_color(method), alpha=0.35 if clinical else 0.95,
                label=f"{method} ({len(seq)} beams)")
    ax.set(xlabel="x (mm)", ylabel="y (mm)", zlabel="z (mm)")
    ax.set_title(f"{instance.name}: robot trajectory on the node sphere (paper Figure 5 analog)")
    ax.legend(fontsize=8, loc="upper left")
    ax.set_box_aspect(np.ptp(xyz, axis=0) + 1e-9)
    fig.tight_layout()
    return save_figure(fig, path)
