"""Perturbed copies of tests/data/jam-64.toml, flown in the fast simulator: the measurement
behind the deadlock escalation (docs/architecture.md, "Deadlock").

Each drone of jam-64 not at its goal is moved by a random step (normal, sigma across, sigma/3
up, z kept in 0.1..1.9 m; a step that would bring it within 0.33 m of another drone is drawn
again, up to 50 times, else the drone stays). Seed -1 is jam-64 itself.

    .venv/bin/python tests/data/jam_variants.py --seeds=-1..88            # escalation on
    .venv/bin/python tests/data/jam_variants.py --seeds=-1..88 --plain    # right-hand rule only
    .venv/bin/python tests/data/jam_variants.py --write 2 OUT.toml        # one variant's file
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from multiprocessing import Pool
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from protocol.scenario import Scenario, resolve_scenario  # noqa: E402
from sim.fast import simulate  # noqa: E402

BASE = Path(__file__).parent / "jam-64.toml"
SIGMA_M = 0.15
DURATION_S = 60.0


def variant(seed: int, sigma: float = SIGMA_M) -> Scenario:
    sc = dataclasses.replace(resolve_scenario(str(BASE)), duration=DURATION_S)
    if seed < 0:
        return sc
    starts, goals = sc.starts(), sc.goals()
    rng = np.random.default_rng(seed)
    jammed = np.linalg.norm(starts - goals, axis=1) > sc.goal_tolerance
    s = starts.copy()
    for i in np.nonzero(jammed)[0]:
        for _ in range(50):
            p = s[i] + np.concatenate([rng.normal(0, sigma, 2), rng.normal(0, sigma / 3, 1)])
            p[2] = min(max(p[2], 0.1), 1.9)
            if np.linalg.norm(np.delete(s, i, 0) - p, axis=1).min() > 0.33:
                s[i] = p
                break
    agents = tuple(dataclasses.replace(a, start=tuple(float(x) for x in s[i]))
                   for i, a in enumerate(sc.agents))
    return dataclasses.replace(sc, agents=agents, name=f"jam-64-variant-{seed}")


def _fly(args: tuple[int, bool]) -> tuple[int, int, float | None, float, int]:
    seed, plain = args
    r = simulate(variant(seed), planner_overrides={"deadlock_escalate": False} if plain else None)
    return seed, r.arrived, r.termination_time_s, r.min_distance_m, r.violations


def _write(seed: int, out: Path) -> None:
    sc = variant(seed)
    vec = lambda v: "[" + ", ".join(repr(float(x)) for x in v) + "]"  # noqa: E731
    lines = [f"# tests/data/jam_variants.py --write {seed}", "version = 1",
             f'name = "{sc.name}"', f"r_min = {sc.r_min}", f"duration = {sc.duration}",
             f"goal_tolerance = {sc.goal_tolerance}", "", "[bounds]",
             f"min = {vec(sc.bounds_min)}", f"max = {vec(sc.bounds_max)}"]
    for a in sc.agents:
        lines += ["", "[[agents]]", f'id = "{a.id}"', f"start = {vec(a.start)}",
                  f"goal = {vec(a.goal)}"]
    out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(f"wrote {out}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="-1..29", help="A..B (inclusive) or a comma list")
    ap.add_argument("--plain", action="store_true", help="deadlock_escalate off")
    ap.add_argument("--write", nargs=2, metavar=("SEED", "OUT"), help="write one variant")
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    if args.write:
        _write(int(args.write[0]), Path(args.write[1]))
        return 0
    if ".." in args.seeds:
        lo, hi = (int(x) for x in args.seeds.split(".."))
        seeds = list(range(lo, hi + 1))
    else:
        seeds = [int(x) for x in args.seeds.split(",")]
    stuck = 0
    with Pool(args.jobs) as pool:
        for seed, arrived, t, dmin, viol in pool.imap(_fly, [(s, args.plain) for s in seeds]):
            stuck += arrived < 64
            print(f"seed {seed:3d}: arrived {arrived}/64  T {t if t is None else round(t, 2)}"
                  f"  min distance {dmin:.3f} m  violations {viol}", flush=True)
    print(f"{len(seeds) - stuck} of {len(seeds)} flew out in {DURATION_S:.0f} s"
          f" ({'right-hand rule only' if args.plain else 'escalation'})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
