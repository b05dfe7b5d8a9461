"""The paper's kind of figure: top and side views of the trajectories, r_min circles at the
closest approach, goals as diamonds, one colour per agent."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from sim.fast import SimResult


def run_title(result: SimResult, name: str) -> str:
    """What a fast-simulator run flew: the scenario, its termination time and min distance."""
    t = result.termination_time_s
    return (f"{name}: T = {float('nan') if t is None else t:.2f} s, min distance "
            f"{result.min_distance_m:.3f} m")


def plot_result(result: SimResult, name: str, path: str | Path, note: str = "") -> Path:
    """:func:`plot_run` of a fast-simulator run, titled by :func:`run_title` (and ``note``
    on a line of its own)."""
    title = run_title(result, name) + (f"\n{note}" if note else "")
    return plot_run(result.trajectories, result.goals, result.r_min, path, title=title,
                    ids=result.ids)


def plot_run(trajectories: np.ndarray, goals: np.ndarray, r_min: float, path: str | Path,
             title: str = "", ids: tuple[str, ...] = ()) -> Path:
    """Write a PNG. trajectories: (steps, n, 3) [m]; goals: (n, 3) [m]."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    n = trajectories.shape[1]
    cmap = plt.get_cmap("tab10" if n <= 10 else "tab20" if n <= 20 else "hsv")
    fig, (ax_top, ax_side) = plt.subplots(1, 2, figsize=(12, 5.5))
    # closest approach of the run
    d = trajectories[:, :, None, :] - trajectories[:, None, :, :]
    dist = np.linalg.norm(d, axis=-1)
    dist[:, np.arange(n), np.arange(n)] = np.inf
    k, i, j = np.unravel_index(int(np.argmin(dist)), dist.shape) if n > 1 else (0, 0, 0)
    for a in range(n):
        c = cmap(a / max(n - 1, 1)) if n > 20 else cmap(a % cmap.N)
        xs, ys, zs = trajectories[:, a, 0], trajectories[:, a, 1], trajectories[:, a, 2]
        label = ids[a] if ids else f"a{a}"
        ax_top.plot(xs, ys, color=c, lw=1.5, label=label)
        ax_top.plot(xs[0], ys[0], "o", color=c, ms=5)
        ax_top.plot(goals[a, 0], goals[a, 1], "D", color=c, ms=7, mfc="none", mew=1.5)
        ax_side.plot(xs, zs, color=c, lw=1.5)
        ax_side.plot(goals[a, 0], goals[a, 2], "D", color=c, ms=7, mfc="none", mew=1.5)
        # r_min circle at the run's closest approach, in both views
        if n > 1 and a in (i, j):
            ax_top.add_patch(plt.Circle((xs[k], ys[k]), r_min / 2, color=c, fill=False, ls="--"))
            ax_side.add_patch(plt.Circle((xs[k], zs[k]), r_min / 2, color=c, fill=False,
                                         ls="--"))
    if n > 1:  # the closest pair joined, where and when it was closest
        p, q = trajectories[k, i], trajectories[k, j]
        what = f"closest pair {ids[i] if ids else i}-{ids[j] if ids else j}"
        ax_top.plot([p[0], q[0]], [p[1], q[1]], "k-", lw=1.2, label=what)
        ax_side.plot([p[0], q[0]], [p[2], q[2]], "k-", lw=1.2)
    ax_top.set_title("top view (x-y) [m]" + (f"; closest approach {dist[k, i, j]:.3f} m" if n > 1 else ""))
    ax_side.set_title("side view (x-z) [m]")
    for ax in (ax_top, ax_side):
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
    ax_top.set_xlabel("x [m]")
    ax_top.set_ylabel("y [m]")
    ax_side.set_xlabel("x [m]")
    ax_side.set_ylabel("z [m]")
    # the legend outside the axes, right of the side view: o start, diamond goal
    handles, labels = ax_top.get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=7, loc="center left", bbox_to_anchor=(1.0, 0.5),
               ncol=1 if n <= 16 else 2, title="o start, \u25c7 goal", title_fontsize=7)
    fig.suptitle(title + f"  (dashed: r_min/2 = {r_min / 2:.2f} m around the closest pair)")
    fig.tight_layout()
    return save_png(fig, path)


def save_png(fig: Any, path: Path) -> Path:
    """Write the matplotlib figure ``fig`` to ``path`` as PNG (atomically) and close it."""
    import io

    import matplotlib.pyplot as plt

    from protocol.files import write_atomic

    buf = io.BytesIO()
    fig.savefig(buf, dpi=110, format="png", bbox_inches="tight")
    plt.close(fig)
    return write_atomic(path, buf.getvalue())
