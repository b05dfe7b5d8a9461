"""The bench's planner part: for 1, 3, 7 and 15 neighbours in conflict, the planner step
(assembly + solve + unpacking) with its default solver, the QP solve time with DAQP (warm-
started from the previous solve) and with Clarabel, the same QPs solved through CasADi's
qpOASES plugin (the paper's toolchain) as the baseline, and the plan decode times against
msgpack's unpacking."""

from __future__ import annotations

import sys
import time
import timeit
from typing import Any, NamedTuple

import numpy as np

from agent.commitment import Commitment
from agent.planner import (
    NeighbourPrediction,
    NeighbourSet,
    Planner,
    PlannerConfig,
    PlanResult,
    PlanStatus,
    Trajectory,
)
from agent.qp import QpSolution
from agent.qp_structure import QpStructure, make_structure
from bench.tables import Table

CONFLICT_COUNTS = (1, 3, 7, 15)


class Instance(NamedTuple):
    """One planner input: the state (p0 [m], v0 [m/s]), the goal [m] and the neighbours'
    predictions at the planner's sample times from now; and the same scene one period
    earlier (``p_prev``, ``nbs_prev``), which the planner plans first, untimed, as in flight."""

    p0: np.ndarray
    v0: np.ndarray
    goal: np.ndarray
    nbs: NeighbourSet
    p_prev: np.ndarray
    nbs_prev: NeighbourSet


def _instances(k: int, count: int, seed: int) -> list[Instance]:
    """QP inputs with exactly ``k`` neighbours on a collision course with the agent: the
    agent flies along +x; each neighbour crosses its predicted path at a random time from a
    random direction, within the planning radius, at constant velocity. The neighbours come
    in columns, as the agent's neighbour table hands them to the planner."""
    rng = np.random.default_rng(seed)
    cfg = PlannerConfig(bounds_min=(-4, -4, 0), bounds_max=(4, 4, 3))
    ts = Planner(cfg).sample_times
    out: list[Instance] = []
    while len(out) < count:
        p0 = np.array([-1.0, 0.0, 1.2]) + rng.normal(0, 0.05, 3)
        v0 = np.array([0.7, 0.0, 0.0]) + rng.normal(0, 0.05, 3)
        goal = np.array([2.0, 0.0, 1.2])
        own = p0[None, :] + ts[:, None] * v0[None, :]
        nbs, prev = [], []
        for j in range(k):
            t_cross = rng.uniform(0.6, 2.8)
            s = round(t_cross / cfg.h)
            ang = rng.uniform(0, 2 * np.pi)
            vel = 0.8 * np.array([np.cos(ang), np.sin(ang), rng.uniform(-0.1, 0.1)])
            miss = rng.normal(0, 0.08, 3)
            pos = own[s] + miss + (ts - ts[s])[:, None] * vel[None, :]
            nbs.append(NeighbourPrediction(f"n{j}", pos))
            prev.append(NeighbourPrediction(f"n{j}", pos - cfg.h * vel))
        out.append(Instance(p0, v0, goal, NeighbourSet.of(nbs), p0 - cfg.h * v0,
                            NeighbourSet.of(prev)))
    return out


def _straight_plan(planner: Planner, p0: np.ndarray, v0: np.ndarray,
                   t0: float = 0.0) -> Trajectory:
    """The agent's previous plan: straight on at v0 from p0 at t0 [s] (control points at
    the Greville abscissae represent a constant-velocity line exactly)."""
    b = planner.basis
    greville = np.array([b.knots[m + 1 : m + 1 + b.degree].mean() for m in range(b.n_ctrl)])
    return Trajectory(ctrl=p0[None, :] + greville[:, None] * v0[None, :], t0=t0, basis=b)


def _stats(xs: list[float]) -> tuple[float, float]:
    a = np.asarray(xs)
    return float(np.median(a)), float(np.percentile(a, 99))


def _first_qp(planner: Planner, p0: np.ndarray, v0: np.ndarray, goal: np.ndarray,
              nbs: NeighbourSet, now: float) -> dict[str, Any]:
    """Plan from this state (untimed) and return the QP of the period's first solve, as
    solved: the one every period solves, and the one the next period's solve starts from
    (the commitment solves some periods once more without its rows; export_qp gives the last
    QP solved)."""
    commitment = planner.commitment
    first: list[dict[str, Any]] = []

    def keep_first(st: QpStructure, sol: QpSolution) -> QpSolution:
        first.append({**st.export(), "obj": sol.obj, "ids": st.ids})
        return Commitment.yield_to_separation(commitment, st, sol)

    commitment.yield_to_separation = keep_first  # type: ignore[method-assign]
    try:
        planner.plan(p0, v0, goal, nbs, now)
    finally:
        del commitment.yield_to_separation
    return first[0] if first else planner.export_qp()


def _plan(planner: Planner, inst: Instance, exported: list[Any] | None = None) -> PlanResult:
    """Plan ``inst``: its previous period first (untimed: the working set the step starts
    from), then the timed step; the first QPs of both periods (:func:`_first_qp`) appended
    to ``exported``."""
    h = planner.config.h
    planner.prev_plan = _straight_plan(planner, inst.p_prev, inst.v0, -h)
    planner.restart_progress()
    if exported is None:
        planner.plan(inst.p_prev, inst.v0, inst.goal, inst.nbs_prev, -h)
    else:
        exported.append(_first_qp(planner, inst.p_prev, inst.v0, inst.goal, inst.nbs_prev, -h))
    planner.prev_plan = _straight_plan(planner, inst.p0, inst.v0)
    planner.restart_progress()
    res = planner.plan(inst.p0, inst.v0, inst.goal, inst.nbs, 0.0)
    if exported is not None:  # the same step again, untimed, for its first QP
        planner.prev_plan = _straight_plan(planner, inst.p0, inst.v0)
        planner.restart_progress()
        exported.append(_first_qp(planner, inst.p0, inst.v0, inst.goal, inst.nbs, 0.0))
    return res


def _round(planner: Planner, data: list[Instance], qps: list[Any] | None = None
           ) -> dict[str, list[float]]:
    """One pass of ``planner`` over the instances: step and QP times [ms], conflicts
    constrained and solved plans; the QPs (previous period, step) into ``qps``."""
    out: dict[str, list[float]] = {"step": [], "qp": [], "k": [], "ok": []}
    for inst in data:
        res = _plan(planner, inst, qps)
        out["step"].append(res.step_ms)
        out["qp"].append(res.qp_ms)
        out["k"].append(res.conflicts)
        out["ok"].append(float(res.status is PlanStatus.OK))
    return out


def _least(planner: Planner, data: list[Instance], rounds: int,
           qps: list[dict[str, Any]]) -> dict[str, list[float]]:
    """``rounds`` passes over the instances, each instance's least step and QP time of them
    (the machine is shared: a pass preempted at one instance keeps its other times); the
    QPs of the last pass into ``qps``."""
    for inst in data[:20]:  # warm-up: the structures that will occur
        _plan(planner, inst)
    best: dict[str, list[float]] | None = None
    for r in range(rounds):
        out = _round(planner, data, qps if r == rounds - 1 else None)
        if best is not None:
            for key in ("step", "qp"):
                out[key] = np.minimum(out[key], best[key]).tolist()
        best = out
    assert best is not None
    return best


class _Solves:
    """The exported QPs solved again by one solver, in a structure per conflict count of
    the planner's own templates (set up once, its buffers refilled per QP, as qpOASES'
    solver per shape)."""

    def __init__(self, planner: Planner, solver: str) -> None:
        self.planner, self.solver = planner, solver
        self.structs: dict[int, QpStructure] = {}

    def load(self, qp: dict[str, Any]) -> QpStructure:
        """The structure for ``qp``, its buffers filled with it."""
        pl = self.planner
        k = qp["q"].size - 3 * pl.n_free
        st = self.structs.get(k)
        if st is None:
            st = self.structs[k] = make_structure(pl.templates, pl.qp, k, self.solver,
                                                  pl.config.fast_settings)
        st.q[:], st.a_data[:], st.b[:] = qp["q"], qp["A"].data, qp["b"]
        return st

    def timed(self, qps: list[dict[str, Any]], warm: bool) -> tuple[list[float], list[float]]:
        """Each step's first QP (the odd entries of ``qps``) solved cold, or ``warm`` from
        the working set of its previous period's first QP (solved first, untimed): the wall
        times [ms] of the solver's data update and solve, and the objectives."""
        times, objs = [], []
        for prev, qp in zip(qps[0::2], qps[1::2], strict=True):
            if warm:
                before = self.load(prev)
                before.first.start_from(None, (), ())
                before.solve()
            st = self.load(qp)
            if warm:
                st.first.start_from(before.first, prev["ids"], qp["ids"])
            else:
                st.first.start_from(None, (), ())
            t0 = time.perf_counter()
            sol = st.solve()
            times.append((time.perf_counter() - t0) * 1e3)
            objs.append(sol.obj if sol.solved else float("nan"))
        return times, objs

    @property
    def fallbacks(self) -> int:
        return sum(st.fallbacks for st in self.structs.values())


def _least_solves(solves: _Solves, qps: list[dict[str, Any]], warm: bool, rounds: int
                  ) -> tuple[list[float], list[float]]:
    """:meth:`_Solves.timed` in ``rounds`` passes, each QP's least time of them."""
    times, objs = solves.timed(qps, warm)
    for _ in range(rounds - 1):
        times = np.minimum(times, solves.timed(qps, warm)[0]).tolist()
    return times, objs


def bench_planner(instances: int = 300, seed: int = 7, rounds: int = 3) -> list[dict[str, Any]]:
    """Per conflict count: the planner step and its QP time with its default solver (warm
    from the previous period), the QPs it solved solved again by DAQP (cold and warm) and
    by Clarabel, and by CasADi/qpOASES as the baseline."""
    ca: Any
    try:
        import casadi as ca
    except ImportError:  # the `bench` extra is not installed
        ca = None
    rows = []
    cfg = PlannerConfig(bounds_min=(-4, -4, 0), bounds_max=(4, 4, 3))
    for k in CONFLICT_COUNTS:
        data = _instances(k, instances, seed + k)
        planner = Planner(cfg)
        qps: list[dict[str, Any]] = []
        best = _least(planner, data, rounds, qps)
        row: dict[str, Any] = {
            "neighbours_in_conflict": k,
            "solver": planner.solver,
            "constrained_mean": float(np.mean(best["k"])),
            "constrained_min": int(np.min(best["k"])),
            "solved": int(sum(best["ok"])),
            "instances": len(data),
            "solver_fallbacks": planner.solver_fallbacks,
        }
        row["step_ms_median"], row["step_ms_p99"] = _stats(best["step"])
        row["planner_qp_ms_median"], row["planner_qp_ms_p99"] = _stats(best["qp"])
        clar, clar_obj = _least_solves(_Solves(planner, "clarabel"), qps, False, rounds)
        row["clarabel_ms_median"], row["clarabel_ms_p99"] = _stats(clar)
        if planner.solver == "daqp":
            daqp = _Solves(planner, "daqp")
            cold, daqp_obj = _least_solves(daqp, qps, False, rounds)
            warm, _ = _least_solves(daqp, qps, True, rounds)
            row["daqp_ms_median"], row["daqp_ms_p99"] = _stats(cold)
            row["daqp_warm_ms_median"], row["daqp_warm_ms_p99"] = _stats(warm)
            row["daqp_fallbacks"] = daqp.fallbacks
            row["daqp_clarabel_obj_rel_diff_max"] = float(np.max(
                np.abs(np.subtract(daqp_obj, clar_obj)) / np.maximum(1.0, np.abs(clar_obj))))
        if ca is not None:
            row.update(_casadi_baseline(ca, qps[1::2], rounds))
        rows.append(_ratios(row))
    return rows


def _ratios(row: dict[str, Any]) -> dict[str, Any]:
    """The ratios the targets speak of, added to ``row``."""
    cas = row.get("casadi_qpoases_ms_median")
    for name in ("daqp", "daqp_warm", "clarabel"):
        if cas is not None and row.get(f"{name}_ms_median"):
            row[f"qpoases_over_{name}"] = cas / row[f"{name}_ms_median"]
    if cas is not None:
        row["qpoases_over_step"] = cas / row["step_ms_median"]
        row["qpoases_with_conversion_over_step"] = (
            row["casadi_qpoases_with_conversion_ms_median"] / row["step_ms_median"])
    row["step_p99_over_median"] = row["step_ms_p99"] / row["step_ms_median"]
    for name in ("daqp", "daqp_warm"):
        if row.get(f"{name}_ms_median"):
            row[f"{name}_p99_over_median"] = row[f"{name}_ms_p99"] / row[f"{name}_ms_median"]
    return row


def _casadi_baseline(ca: Any, qps: list[dict[str, Any]], rounds: int = 1) -> dict[str, Any]:
    """Solve the same QPs with CasADi's qpOASES plugin, a solver per shape, each QP's least
    time of ``rounds``: the solver call alone [ms], and with the conversion of its numpy
    arguments to CasADi matrices before it."""
    solvers: dict[tuple[int, int], Any] = {}
    dense = []
    for qp in qps:
        pd = qp["P"].toarray()
        h = pd + pd.T - np.diag(np.diag(pd))  # full symmetric Hessian from the upper triangle
        a = qp["A"].toarray()
        if a.shape not in solvers:
            pattern = {"h": ca.DM(h).sparsity(), "a": ca.DM(a).sparsity()}
            opts = {"printLevel": "none", "error_on_fail": False}
            solvers[a.shape] = _quiet(lambda p=pattern, o=opts: ca.conic("bench", "qpoases", p,
                                                                         o))
        lba = np.full(len(qp["b"]), -np.inf)
        lba[: qp["n_eq"]] = qp["b"][: qp["n_eq"]]
        dense.append((solvers[a.shape], h, a, lba))
    call = np.full(len(qps), np.inf)
    convert = np.full(len(qps), np.inf)
    agree: list[float] = []
    for _ in range(rounds):
        agree = []
        for i, ((solver, h, a, lba), qp) in enumerate(zip(dense, qps, strict=True)):
            t0 = time.perf_counter()
            kw = {"h": ca.DM(h), "g": ca.DM(qp["q"]), "a": ca.DM(a), "lba": ca.DM(lba),
                  "uba": ca.DM(qp["b"])}
            t1 = time.perf_counter()
            sol = solver(**kw)
            t2 = time.perf_counter()
            call[i] = min(call[i], (t2 - t1) * 1e3)
            convert[i] = min(convert[i], (t2 - t0) * 1e3)
            if np.isfinite(qp["obj"]):
                agree.append(abs(float(sol["cost"]) - qp["obj"]) / max(1.0, abs(qp["obj"])))
    med, p99 = _stats(call.tolist())
    return {"casadi_qpoases_ms_median": med, "casadi_qpoases_ms_p99": p99,
            "casadi_qpoases_with_conversion_ms_median": float(np.median(convert)),
            "objective_rel_diff_median": float(np.median(agree)) if agree else None}


def _quiet(fn: Any) -> Any:
    """Run ``fn`` with the C-level stdout silenced (qpOASES prints a licence banner)."""
    import os

    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        return fn()
    finally:
        os.dup2(saved, 1)
        os.close(devnull)
        os.close(saved)


def bench_codec(n: int = 2000, rounds: int = 5) -> dict[str, Any]:
    """Per-plan decode times [us], quietest of ``rounds``: msgpack's unpacking of the bytes
    (the baseline), the full checked decode, and the agents' fast path (codec._fast_plan)."""
    import msgpack

    from protocol import keys
    from protocol.codec import decode, decode_from_key, encode
    from protocol.messages import Plan as PlanMsg
    from protocol.messages import PlanStatus

    rng = np.random.default_rng(7)
    payload = encode(PlanMsg(sender="a1", seq=1, stamp_ns=1, t0_ns=1, degree=3,
                             ctrl_pts_m=rng.normal(size=(6, 3)), horizon_s=3.0,
                             r_safe_m=0.45, v_max_mps=1.73, status=PlanStatus.OK))
    key = keys.plan_key("bench", "a1")
    fns = {"msgpack_unpackb_us": lambda: msgpack.unpackb(payload),
           "decode_full_us": lambda: decode(payload, PlanMsg),
           "decode_fast_us": lambda: decode_from_key(key, payload, PlanMsg, swarm="bench")}
    best = {k: min(timeit.timeit(f, number=n) for _ in range(rounds)) / n * 1e6
            for k, f in fns.items()}
    return best


def _ms(r: dict[str, Any], key: str) -> str:
    v = r.get(key)
    return "-" if v is None else f"{v:.3f}"


def _x(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f}x"


def planner_table(rows: list[dict[str, Any]]) -> Table:
    """Times per conflict count: the step and its QP time with the planner's solver, and
    the same QPs solved by DAQP (cold and warm), Clarabel and qpOASES."""
    head = ("conflicts", "solver", "step med [ms]", "step p99", "planner QP med [ms]",
            "DAQP cold med [ms]", "DAQP cold p99", "DAQP warm med [ms]", "DAQP warm p99",
            "Clarabel med [ms]", "Clarabel p99", "CasADi/qpOASES med [ms]", "qpOASES p99",
            "qpOASES with conversion med [ms]", "solved", "fallbacks")
    keys = ("step_ms_median", "step_ms_p99", "planner_qp_ms_median", "daqp_ms_median",
            "daqp_ms_p99", "daqp_warm_ms_median", "daqp_warm_ms_p99", "clarabel_ms_median",
            "clarabel_ms_p99", "casadi_qpoases_ms_median", "casadi_qpoases_ms_p99",
            "casadi_qpoases_with_conversion_ms_median")
    lines = [(str(r["neighbours_in_conflict"]), r["solver"], *(_ms(r, key) for key in keys),
              f"{r['solved']}/{r['instances']}", str(r["solver_fallbacks"])) for r in rows]
    return Table(head, lines, align="rl", title=(
        "times per conflict count: the step (assembly, solve, unpacking) and its QP time "
        "(every solve of the step, with the commitment's re-solve without its rows) with the "
        "planner's solver, each step warm from the same scene one period earlier; the "
        "step's first QP solved again by DAQP, cold and warm (from the previous period's "
        "first QP), by Clarabel and by CasADi/qpOASES (both cold; qpOASES: the solver call "
        "alone, and with its arguments' conversion from numpy); each instance's least time "
        "of the rounds"))


def ratio_table(rows: list[dict[str, Any]]) -> Table:
    """The ratios of :func:`planner_table`'s times that the targets speak of, and how far
    DAQP's objectives are from Clarabel's."""
    head = ("conflicts", "qpOASES / DAQP cold", "qpOASES / DAQP warm", "qpOASES / step",
            "qpOASES with conversion / step", "step p99 / med", "DAQP cold p99 / med", "DAQP warm p99 / med",
            "qpOASES / Clarabel", "DAQP vs Clarabel objective")
    keys = ("qpoases_over_daqp", "qpoases_over_daqp_warm", "qpoases_over_step",
            "qpoases_with_conversion_over_step", "step_p99_over_median", "daqp_p99_over_median", "daqp_warm_p99_over_median",
            "qpoases_over_clarabel")
    lines = []
    for r in rows:
        diff = r.get("daqp_clarabel_obj_rel_diff_max")
        lines.append((str(r["neighbours_in_conflict"]), *(_x(r.get(key)) for key in keys),
                      "-" if diff is None else f"{diff:.1e}"))
    return Table(head, lines, title="ratios (targets: qpOASES / DAQP >= 4x at 7 and 15 "
                 "conflicts, qpOASES / step >= 2x, p99 / median <= 2x; objective: the "
                 "largest relative difference)")


def codec_table(c: dict[str, float]) -> Table:
    return Table(
        ("msgpack.unpackb [us]", "full decode [us]", "fast path [us]", "full/unpackb",
         "fast/unpackb"),
        [(f"{c['msgpack_unpackb_us']:.1f}", f"{c['decode_full_us']:.1f}",
          f"{c['decode_fast_us']:.1f}", f"{c['decode_full_us'] / c['msgpack_unpackb_us']:.1f}x",
          f"{c['decode_fast_us'] / c['msgpack_unpackb_us']:.1f}x")],
        title="plan decode, 6 control points (per plan, quietest of 5; msgpack's unpacking "
        "as the baseline)")
