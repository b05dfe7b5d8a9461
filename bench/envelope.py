"""The safety envelope: flights over wind gusts, estimate noise (with a drifting bias) and
tracking lag, on paper-8, random:16:1 and two antipodal crowds, several seeds per cell in the
fast simulator, and spot checks of the same cells with ``swarm up`` (real processes).

Each cell flies the scenario with its ``[plant]`` table set (``gust_sigma_mps``,
``est_noise_m``, ``est_bias_m`` = half the noise, ``lag_s``, ``seed``) on the envelope's
airframe (:data:`AIRFRAME`); the agents derive their margin from it
(:func:`agent.config.margin_choice_for`), and a scenario that airframe or that margin cannot
fly is refused, as ``swarm`` refuses it. ``swarm bench --only envelope`` runs it
(:mod:`bench.run`); the plot goes beside the Markdown report (``img/envelope.png``).
"""

from __future__ import annotations

import itertools
import json
import multiprocessing
import subprocess
import sys
import tempfile
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

GUSTS = (0.0, 2.0, 4.0)  # gust velocity std per axis [m/s]
NOISES = (0.0, 0.02, 0.05, 0.10)  # estimate white noise std per axis [m]
LAGS = (0.0, 0.1, 0.2)  # tracking lag [s]
SCENARIOS = ("paper-8", "random:16:1", "antipodal:10", "antipodal:16")
BIAS_SHARE = 0.5  # the estimate's drifting bias: this times the noise (std per axis)
# the envelope's airframe: a PX4-style cascade with the velocity loop's integrator and about
# 45 degrees of tilt (10 m/s^2 per axis); the [plant] defaults (PD, 6 m/s^2) cannot hold
# plans in 4 m/s gusts and are refused there (agent.error_budget.authority_needed)
AIRFRAME = {"ki": 12.0, "accel_max_mps2": 10.0}
TARGET = (4.0, 0.05, 0.2)  # zero violations and all arrived up to these (gust, noise, lag)
QUICK: dict[str, Any] = {"gusts": (0.0, 4.0), "noises": (0.0, 0.05), "lags": (0.0, 0.2),
         "scenarios": ("paper-8", "random:16:1"), "seeds": 1}
FULL: dict[str, Any] = {"gusts": GUSTS, "noises": NOISES, "lags": LAGS, "scenarios": SCENARIOS, "seeds": 3}
#: ``swarm up`` spot checks: (scenario, gusts, noise, lag, seed)
SPOTS = (("paper-8", 4.0, 0.05, 0.2, 0), ("paper-8", 2.0, 0.02, 0.1, 1),
         ("random:16:1", 4.0, 0.05, 0.2, 0))
SPOT_TIMEOUT_S = 300.0

Job = tuple[str, float, float, float, int]


def plant_keys(gust: float, noise: float, lag: float, seed: int) -> dict[str, Any]:
    """A cell's ``[plant]`` keys: the airframe, the errors and the seed."""
    return {**AIRFRAME, "gust_sigma_mps": gust, "est_noise_m": noise,
            "est_bias_m": BIAS_SHARE * noise, "lag_s": lag, "seed": seed}


def _refusal(text: str) -> str:
    """What kind of refusal a ScenarioError's text is, in a word or two."""
    if "authority" in text:
        return "authority"
    return "goals" if "goals of" in text else "box fill"


def run_cell(job: Job) -> dict[str, Any]:
    """One fast-simulator flight: scenario ``spec`` with gusts [m/s], noise [m], lag [s] and
    seed; or its refusal."""
    from agent.config import margin_choice_for
    from protocol.scenario import ScenarioError, resolve_scenario
    from sim.fast import simulate

    spec, gust, noise, lag, seed = job
    sc = resolve_scenario(spec).with_plant(**plant_keys(gust, noise, lag, seed))
    out: dict[str, Any] = {"spec": spec, "gust": gust, "noise": noise, "lag": lag, "seed": seed,
                           "n": sc.n, "margin": margin_choice_for(sc).margin_m}
    try:
        r = simulate(sc)
    except ScenarioError as e:
        return {**out, "refused": _refusal(str(e)), "why": str(e)}
    return {**out, "refused": "", "arrived": r.arrived, "violations": r.violations,
            "min_d": r.min_distance_m, "track_p99": float(r.tracking_error_m[:, 1].max()),
            "est_p99": float(r.estimate_error_m[:, 1].max())}


def sweep(grid: dict[str, Any], workers: int = 2,
          progress: Callable[[str], None] = print) -> list[dict[str, Any]]:
    """Every cell of ``grid`` (:data:`FULL` or :data:`QUICK`) and seed, ``workers`` at a
    time, sorted by scenario, gusts, noise, lag and seed."""
    jobs: list[Job] = list(itertools.product(grid["scenarios"], grid["gusts"], grid["noises"],
                                             grid["lags"], range(grid["seeds"])))
    results = []
    with multiprocessing.Pool(max(1, workers)) as pool:
        for r in pool.imap_unordered(run_cell, jobs):
            results.append(r)
            progress(f"envelope {len(results)}/{len(jobs)}: {r['spec']} gusts {r['gust']:g} "
                     f"noise {r['noise']:g} lag {r['lag']:g} seed {r['seed']}: "
                     + (f"refused ({r['refused']})" if r["refused"] else
                        f"{r['violations']} violations, {r['arrived']}/{r['n']} arrived, "
                        f"{r['min_d']:.3f} m"))
    order = list(grid["scenarios"])
    return sorted(results, key=lambda r: (order.index(r["spec"]), r["gust"], r["noise"],
                                          r["lag"], r["seed"]))


def spot_check(job: Job, log_root: Path) -> dict[str, Any]:
    """One ``swarm up`` flight of a cell (real processes over Zenoh, the plant flags set),
    its report's figures; ``error`` says why there is no report."""
    spec, gust, noise, lag, seed = job
    folder = Path(tempfile.mkdtemp(prefix="spot-", dir=log_root))
    flags = {"--gust": gust, "--est-noise": noise, "--est-bias": BIAS_SHARE * noise,
             "--lag": lag, "--seed": seed, "--ki": AIRFRAME["ki"],
             "--accel-max": AIRFRAME["accel_max_mps2"]}
    argv = [sys.executable, "-m", "coordinator.cli", "up", spec, "--quiet",
            "--logs", str(folder), "--json", str(folder / "report.json"),
            *itertools.chain.from_iterable((k, f"{v:g}") for k, v in flags.items())]
    out: dict[str, Any] = {"spec": spec, "gust": gust, "noise": noise, "lag": lag,
                           "seed": seed, "logs": str(folder)}
    try:
        done = subprocess.run(argv, capture_output=True, text=True, timeout=SPOT_TIMEOUT_S,
                              check=False)
    except subprocess.TimeoutExpired:
        return {**out, "error": f"no end within {SPOT_TIMEOUT_S:g} s"}
    try:
        rep = json.loads((folder / "report.json").read_text())
    except (OSError, ValueError):
        tail = (done.stdout + done.stderr).strip().splitlines()[-1:] or ["no output"]
        return {**out, "error": f"exit {done.returncode}: {tail[0]}"}
    return {**out, "error": "", "n": rep["agents"], "arrived": rep["arrived"],
            "violations": rep["violations"], "min_d": rep["min_distance_m"],
            "margin": rep.get("margin_m"), "failsafe": rep.get("failsafe_brakes", 0),
            "track_p99": (rep.get("tracking_error_m") or {}).get("p99")}


def spot_checks(jobs: Iterable[Job], log_root: Path,
                progress: Callable[[str], None] = print) -> list[dict[str, Any]]:
    """:func:`spot_check` for each cell, one after another (each is a whole swarm)."""
    out = []
    for job in jobs:
        r = spot_check(job, log_root)
        progress(f"envelope spot check {job}: " + (r["error"] or (
            f"{r['violations']} violations, {r['arrived']}/{r['n']} arrived, "
            f"{r['min_d']:.3f} m")))
        out.append(r)
    return out


def cell_text(runs: Sequence[dict[str, Any]]) -> str:
    """A cell: violation steps over its seeds, the fewest arrived / n, the closest pair."""
    if any(r["refused"] for r in runs):
        return f"refused: {runs[0]['refused']}"
    viol = sum(r["violations"] for r in runs)
    arrived = min(r["arrived"] for r in runs)
    mark = "" if viol == 0 and arrived == runs[0]["n"] else " **miss**"
    return (f"{viol} / {arrived}/{runs[0]['n']} / {min(r['min_d'] for r in runs):.3f}"
            f" m{mark}")


def _densest_goals(spec: str) -> str:
    """How close the closest goals of scenario ``spec`` are, apart and along the planner's
    tilted faces (:func:`agent.config.held_separation`), and how far that is over r_min."""
    import numpy as np

    from agent.config import held_separation
    from agent.planner_config import PlannerConfig
    from protocol.scenario import resolve_scenario

    sc, cfg = resolve_scenario(spec), PlannerConfig()
    goals = np.asarray(sc.goals(), dtype=float)
    apart = np.linalg.norm(goals[:, None] - goals[None], axis=2)
    np.fill_diagonal(apart, np.inf)
    held = float(held_separation(goals, cfg.theta, cfg.tilt_deg).min())
    return (f"its goals are {float(apart.min()):.3f} m apart, {held:.3f} m along the "
            f"planner's tilted faces, {held - sc.r_min:.2f} m over r_min")


def intro(seeds: int) -> str:
    """What the envelope's tables show."""
    frame = ", ".join(f"{k} = {v:g}" for k, v in AIRFRAME.items())
    return (f"the fast simulator, {seeds} seed(s) per cell, on the airframe [plant] {frame} "
            "(kp 12, kd 7, drag 0.5 1/s as the defaults); the estimate's drifting bias (OU, "
            f"60 s) has {BIAS_SHARE:g} times the noise's std. Each cell: violation steps "
            "(plant steps closer than r_min, all seeds) / the fewest drones that arrived / "
            "the closest pair; the margin column is the one the agents derived for each "
            "gust column (agent.error_budget). Target: 0 violations and everyone arriving "
            f"up to {TARGET[0]:g} m/s gusts, {TARGET[1] * 100:g} cm noise and {TARGET[2]:g} "
            "s lag on paper-8, random:16:1 and the dense antipodal:10. antipodal:16 is a "
            f"denser crowd, shown for where density ends: {_densest_goals('antipodal:16')}. "
            "Wherever the derived "
            "margin passes that (the margin column: from 5 cm of noise, 4 m/s of gusts, or "
            "2 m/s with lag), two drones holding those goals would come within r_min at the "
            "margin's 3-sigma confidence, so it is refused there. `refused`: the stack does "
            "not start it, because the "
            "airframe lacks the authority for the gusts (`authority`), two goals lie closer "
            "than r_min + margin (`goals`), or the "
            "drones at that radius fill more than 15 % of the box (`box fill`). The misses at "
            "10 cm are drones whose drifting estimate bias (5 cm per axis there) grew past "
            "the 0.1 m goal tolerance: they hold their goal by their estimate, and the truth, "
            "which judges arrival, stays outside it; none of them loses separation.")


def tables(results: Sequence[dict[str, Any]]) -> list[str]:
    """One Markdown table per scenario: rows lag and noise, columns gusts."""
    by: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for r in results:
        by.setdefault((r["spec"], r["gust"], r["noise"], r["lag"]), []).append(r)
    out = []
    for spec in dict.fromkeys(r["spec"] for r in results):
        gusts = sorted({k[1] for k in by if k[0] == spec})
        lines = [f"**{spec}**", "",
                 "| lag [s] | noise [cm] | margin [m] | "
                 + " | ".join(f"gusts {g:g} m/s" for g in gusts) + " |",
                 "|---|---|---|" + "---|" * len(gusts)]
        for lag, noise in sorted({(k[3], k[2]) for k in by if k[0] == spec}):
            cells = [by[(spec, g, noise, lag)] for g in gusts]
            margins = "/".join(f"{c[0]['margin']:.2f}" for c in cells)
            lines.append(f"| {lag:g} | {noise * 100:g} | {margins} | "
                         + " | ".join(cell_text(c) for c in cells) + " |")
        out.append("\n".join(lines))
    return out


def spot_table(spots: Sequence[dict[str, Any]]) -> str:
    """The ``swarm up`` spot checks as a Markdown table."""
    lines = ["`swarm up` spot checks (real processes over Zenoh, the cell's plant flags):", "",
             "| scenario | gusts [m/s] | noise [cm] | lag [s] | margin [m] | violations | "
             "arrived | closest [m] | tracking p99 [m] | failsafe brakes |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for s in spots:
        head = f"| {s['spec']} | {s['gust']:g} | {s['noise'] * 100:g} | {s['lag']:g} | "
        if s["error"]:
            lines.append(head + f"{s['error']} | | | | | |")
            continue
        track = f"{s['track_p99']:.3f}" if s["track_p99"] is not None else "-"
        lines.append(head + f"{s['margin']:.2f} | {s['violations']} | {s['arrived']}/{s['n']}"
                     f" | {s['min_d']:.3f} | {track} | {s['failsafe']} |")
    return "\n".join(lines)


def plot(results: Sequence[dict[str, Any]], path: Path) -> None:
    """Per scenario a grid (rows lag x noise, columns gusts) of the closest pair over
    r_min, cells with violations or missing arrivals marked; written atomically."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from sim.plot import save_png

    specs = list(dict.fromkeys(r["spec"] for r in results))
    fig, axes = plt.subplots(1, len(specs), figsize=(3.0 * len(specs) + 2.4, 6.5),
                             squeeze=False, sharey=True)
    for k, (ax, spec) in enumerate(zip(axes[0], specs, strict=True)):
        rs = [r for r in results if r["spec"] == spec]
        gusts = sorted({r["gust"] for r in rs})
        rows = sorted({(r["lag"], r["noise"]) for r in rs})
        grid = np.full((len(rows), len(gusts)), np.nan)
        for i, (lag, noise) in enumerate(rows):
            for j, g in enumerate(gusts):
                cell = [r for r in rs if (r["lag"], r["noise"], r["gust"]) == (lag, noise, g)]
                ok = [r for r in cell if not r["refused"]]
                if ok:
                    grid[i, j] = min(r["min_d"] for r in ok) / 0.3
                bad = any(r["violations"] or r["arrived"] < r["n"] for r in ok)
                ax.text(j, i, cell[0]["refused"] or f"{grid[i, j]:.2f}" + (" x" if bad else ""),
                        ha="center", va="center", fontsize=7)
        im = ax.imshow(grid, cmap="RdYlGn", vmin=0.5, vmax=1.6, aspect="auto")
        ax.set_xticks(range(len(gusts)), [f"{g:g}" for g in gusts])
        if k == 0:
            ax.set_yticks(range(len(rows)),
                          [f"lag {lag:g} s, noise {n * 100:g} cm" for lag, n in rows])
        ax.set_xlabel("gusts [m/s]")
        ax.set_title(spec)
    fig.suptitle("closest pair / r_min over the seeds (x: violations or not all arrived; "
                 "refused: not started, and why)")
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.6)
    save_png(fig, path)
