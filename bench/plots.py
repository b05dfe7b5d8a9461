"""The bench's plots beside its Markdown report (``img/`` next to it), drawn with matplotlib
from the figures the parts measured:

- :func:`solver_plot` (``img/solvers.png``): per conflict count, the planner step's median
  and the same QPs solved by DAQP (cold, warm), Clarabel and CasADi/qpOASES;
- :func:`scale_plot` (``img/scale.png``): ``swarm up`` against N: at constant density what
  one agent receives and its CPU a period, per plan mode; and the missed periods of the
  scale rows, plans direct and batched.

Each is written atomically (:func:`sim.plot.save_png`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from bench.swarm import ordinary_rows
from sim.plot import save_png

__all__ = ["scale_plot", "solver_plot"]

# (key of a planner row, legend): the solvers the targets compare, the step first
SOLVER_SERIES = (("step_ms_median", "planner step (assembly, solve, unpacking)"),
                 ("daqp_ms_median", "DAQP cold"), ("daqp_warm_ms_median", "DAQP warm"),
                 ("clarabel_ms_median", "Clarabel"),
                 ("casadi_qpoases_ms_median", "CasADi/qpOASES (solver call alone)"))
# (key of a constant-density row, axis label)
DENSITY_SERIES = (("messages_per_s", "messages an agent receives [1/s]"),
                  ("plans_received_per_s", "plans an agent receives [1/s]"),
                  ("agent_ms_per_period", "agent CPU per period [ms]"))


def _pyplot() -> Any:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _plain(minor: bool = False) -> Any:
    """A log axis' tick formatter that writes 0.2, not 2 x 10^-1 (``minor``: only the
    ticks at 2 and 5 times a power of ten)."""
    import math

    from matplotlib.ticker import FuncFormatter

    def label(v: float, _pos: int) -> str:
        lead = round(v / 10 ** math.floor(math.log10(v)), 6) if v > 0 else 0
        return f"{v:g}" if not minor or lead in (2, 5) else ""
    return FuncFormatter(label)


def solver_plot(rows: list[dict[str, Any]], path: Path) -> Path:
    """The planner part's medians per conflict count (log scale), one line per solver."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    ks = [r["neighbours_in_conflict"] for r in rows]
    for key, label in SOLVER_SERIES:
        pts = [(k, r[key]) for k, r in zip(ks, rows, strict=True) if r.get(key) is not None]
        if pts:
            ax.plot(*zip(*pts, strict=True), marker="o", label=label,
                    linewidth=2.5 if key == "step_ms_median" else 1.5)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xticks(ks, [str(k) for k in ks])
    ax.yaxis.set_major_formatter(_plain())
    ax.yaxis.set_minor_formatter(_plain(minor=True))
    ax.set_xlabel("neighbours in conflict")
    ax.set_ylabel("median time [ms]")
    ax.set_title("the planner's QPs by solver (each instance's least time of the rounds)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8)
    return save_png(fig, path)


def scale_plot(scale: list[dict[str, Any]], path: Path) -> Path:
    """``swarm up`` against N: the constant-density rows' per-agent figures by plan mode
    (one panel each), and the scale rows' missed periods, plans direct and batched."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(DENSITY_SERIES) + 1, figsize=(17.0, 4.2))
    fig.subplots_adjust(wspace=0.35)
    for ax in axes:
        ax.set_xscale("log", base=2)
    density = [r for r in scale if r.get("density")]
    for ax, (key, label) in zip(axes, DENSITY_SERIES, strict=False):
        for mode in dict.fromkeys(r.get("plan_mode") for r in density):
            _line(ax, [r for r in density if r.get("plan_mode") == mode], key, f"plans {mode}")
        ax.set_ylabel(label)
        ax.set_title("constant density (random:N:1)", fontsize=9)
        ax.set_ylim(bottom=0)
    ax = axes[-1]
    for batched, label in ((False, "plans direct"), (True, "plans batched")):
        _line(ax, ordinary_rows(scale, batched), "missed_periods_pct", label)
    ax.axhline(1.0, color="grey", linestyle="--", linewidth=1, label="1 % (real time)")
    ax.set_ylabel("missed periods [%]")
    ax.set_title("dense swarms (paper-8, antipodal:N)", fontsize=9)
    for ax in axes:
        ns = sorted({int(n) for line in ax.get_lines() if line.get_marker() == "o"
                     for n in line.get_xdata()})  # the rows' N (not the 1 % line's)
        ax.set_xticks(ns, [str(n) for n in ns])
        ax.set_xlabel("agents N")
        ax.grid(True, alpha=0.3)
        if ns:
            ax.legend(fontsize=8)
    fig.suptitle("swarm up on this machine, one process per agent")
    return save_png(fig, path)


def _line(ax: Any, rows: list[dict[str, Any]], key: str, label: str) -> None:
    """One line of ``rows``' ``key`` against their agent counts (rows without it left out)."""
    pts = sorted((r["agents"], r[key]) for r in rows if r.get(key) is not None)
    if pts:
        ax.plot(*zip(*pts, strict=True), marker="o", label=label)
