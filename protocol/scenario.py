"""Scenario files (TOML, version 1), built-in presets and generators.

A scenario says who starts where, who goes where, the safety radius, the bounds, how long
the run may take, planner overrides, the simulated vehicles ([plant]: wind, tracking lag, state
estimate; checked by ``sim.plant_config.plant_config_for``) and, for the fast simulator,
network conditions.
Every malformed input raises :class:`ScenarioError` naming the file, the key and the value;
the planner overrides are data here, checked against the planner's settings where those are
made (:func:`typed_settings`, called by ``agent.config.planner_config_for``).
"""

from __future__ import annotations

import itertools
import math
import re
import tomllib
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from protocol.errors import ConfigError
from protocol.messages import MAX_AGENTS, MAX_COORD_M

ID_RE = re.compile(r"^[A-Za-z0-9_-]{1,32}$")


class ScenarioError(ConfigError, ValueError):
    """A scenario is malformed; the message names the source, the key and the value.

    :ivar field: the key at fault (``""`` when the error is not about one key).
    :ivar why: what is wrong with its value, without the value (``""`` likewise).
    """

    field = ""
    why = ""


@dataclass(frozen=True)
class NetworkSpec:
    """Simulated network for the fast simulator: one-way delay [s], uniform jitter [s] added
    on top, per-message loss probability, RNG seed."""

    delay_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0
    seed: int = 0


@dataclass(frozen=True)
class AgentSpec:
    id: str
    start: tuple[float, float, float]
    goal: tuple[float, float, float]


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. Positions [m] in the world frame, times [s]; ``planner`` and
    ``plant`` are the [planner] and [plant] tables as written (arrays as tuples), not yet
    checked; ``source`` names the file (or preset) for error messages."""

    name: str
    agents: tuple[AgentSpec, ...]
    r_min: float = 0.3
    duration: float = 30.0
    goal_tolerance: float = 0.1
    bounds_min: tuple[float, float, float] = (-1.8, -1.8, 0.0)
    bounds_max: tuple[float, float, float] = (1.8, 1.8, 2.0)
    planner: dict[str, Any] = field(default_factory=dict)
    network: NetworkSpec = field(default_factory=NetworkSpec)
    source: str = "<preset>"
    plant: dict[str, Any] = field(default_factory=dict)

    @property
    def n(self) -> int:
        return len(self.agents)

    def starts(self) -> np.ndarray:
        return np.array([a.start for a in self.agents], dtype=float)

    def goals(self) -> np.ndarray:
        return np.array([a.goal for a in self.agents], dtype=float)

    def agent(self, agent_id: str) -> AgentSpec:
        for a in self.agents:
            if a.id == agent_id:
                return a
        raise ScenarioError(f"{self.source}: no agent with id {agent_id!r} "
                            f"(ids: {', '.join(a.id for a in self.agents)})")

    def with_network(self, **kw: Any) -> Scenario:
        return replace(self, network=replace(self.network, **kw))

    def with_plant(self, **kw: Any) -> Scenario:
        """This scenario with these [plant] keys set (checked where the plant is made)."""
        return replace(self, plant={**self.plant, **{k: _freeze(v) for k, v in kw.items()}})

    def to_toml(self) -> str:
        """This scenario as a scenario file (TOML) that loads back to it."""
        import tomli_w

        return tomli_w.dumps(self.to_dict())

    def to_dict(self) -> dict[str, Any]:
        return {
            "version": 1, "name": self.name, "r_min": self.r_min, "duration": self.duration,
            "goal_tolerance": self.goal_tolerance,
            "bounds": {"min": list(self.bounds_min), "max": list(self.bounds_max)},
            "agents": [{"id": a.id, "start": list(a.start), "goal": list(a.goal)}
                       for a in self.agents],
            "planner": dict(self.planner),
            "network": {f.name: getattr(self.network, f.name) for f in fields(NetworkSpec)},
            **({"plant": {k: _thaw(v) for k, v in self.plant.items()}} if self.plant else {}),
        }


# --------------------------------------------------------------------------- validation
_TOP_KEYS = {"version", "name", "r_min", "duration", "goal_tolerance", "bounds", "agents",
             "planner", "network", "plant"}


def _err(src: str, key: str, value: Any, why: str) -> ScenarioError:
    exc = ScenarioError(f"{src}: {key} = {value!r}: {why}")
    exc.field, exc.why = key, why
    return exc


def _number(src: str, key: str, v: Any, *, lo: float | None = None, hi: float | None = None,
            lo_open: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise _err(src, key, v, "expected a finite number")
    v = float(v)
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise _err(src, key, v, f"must be {'>' if lo_open else '>='} {lo}")
    if hi is not None and v > hi:
        raise _err(src, key, v, f"must be <= {hi}")
    return v


def _vec3(src: str, key: str, v: Any) -> tuple[float, float, float]:
    if not isinstance(v, list) or len(v) != 3:
        raise _err(src, key, v, "expected a list of 3 numbers [x, y, z] in metres")
    x, y, z = (_number(src, f"{key}[{i}]", e) for i, e in enumerate(v))
    return (x, y, z)


def _position(src: str, key: str, v: Any) -> tuple[float, float, float]:
    """A world position [m], every coordinate within ±MAX_COORD_M (what a message carries)."""
    p = _vec3(src, key, v)
    for i, c in enumerate(p):
        if abs(c) > MAX_COORD_M:
            raise _err(src, f"{key}[{i}]", c, f"must be within ±{MAX_COORD_M:g} m (MAX_COORD_M: "
                       "the largest coordinate a message carries)")
    return p


def _freeze(v: Any) -> Any:
    """TOML arrays (lists) as tuples, nested too."""
    return tuple(_freeze(e) for e in v) if isinstance(v, list) else v


def _thaw(v: Any) -> Any:
    """Tuples as the TOML arrays (lists) they were read from, nested too."""
    return [_thaw(e) for e in v] if isinstance(v, tuple) else v


def _settings_table(src: str, key: str, raw: Any) -> dict[str, Any]:
    """A table of settings (``[planner]``) as data, its arrays as tuples. What its keys and
    values may be is its consumer's schema (:func:`typed_settings`)."""
    if not isinstance(raw, dict):
        raise _err(src, key, raw, "expected a table")
    return {k: _freeze(v) for k, v in raw.items()}


def typed_settings(src: str, section: str, raw: dict[str, Any], defaults: dict[str, Any],
                   check: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """A settings table ``raw`` checked against the ``defaults`` it overrides: every key must
    be one of theirs and every value of its default's type (a string, true or false, an
    integer, a finite number, or 3 numbers for a tuple). Returns the values typed (numbers
    as float, vectors as tuples of floats); ``check`` then sees them. Any error raises
    :class:`ScenarioError` naming ``src``, ``section.key`` and the value."""
    out: dict[str, Any] = {}
    for k, frozen in raw.items():
        key, v = f"{section}.{k}", _thaw(frozen)  # checked, and named, as written
        if k not in defaults:
            raise _err(src, key, v, f"unknown key (known: {', '.join(sorted(defaults))})")
        default = defaults[k]
        if isinstance(default, str):
            if not isinstance(v, str):
                raise _err(src, key, v, "expected a string")
            out[k] = v
        elif isinstance(default, tuple):
            out[k] = _vec3(src, key, v)
        elif isinstance(default, bool):
            if not isinstance(v, bool):
                raise _err(src, key, v, "expected true or false")
            out[k] = v
        elif isinstance(default, int):
            if isinstance(v, bool) or not isinstance(v, int):
                raise _err(src, key, v, "expected an integer")
            out[k] = v
        else:
            out[k] = _number(src, key, v)
    if check is not None:
        try:
            check(out)
        except Exception as exc:  # re-raised with the file named
            raise _err(src, section, {k: _thaw(v) for k, v in raw.items()}, str(exc)) from exc
    return out


def _bounds(src: str, data: dict[str, Any]) -> tuple[tuple[float, float, float],
                                                     tuple[float, float, float]]:
    """The [bounds] table: min and max corners [m], min < max on every axis, within
    ±MAX_COORD_M."""
    bounds = data.get("bounds", {"min": [-1.8, -1.8, 0.0], "max": [1.8, 1.8, 2.0]})
    if not isinstance(bounds, dict) or set(bounds) != {"min", "max"}:
        raise _err(src, "bounds", bounds, "expected a table with keys min and max")
    bmin = _position(src, "bounds.min", bounds["min"])
    bmax = _position(src, "bounds.max", bounds["max"])
    for i in range(3):
        if not bmin[i] < bmax[i]:
            raise _err(src, f"bounds.max[{i}]", bmax[i], f"must be > bounds.min[{i}] = {bmin[i]}")
    return bmin, bmax


def _agent(src: str, i: int, a: Any, bmin: tuple[float, ...], bmax: tuple[float, ...]
           ) -> AgentSpec:
    """The ``i``-th [[agents]] table: an id, a start and a goal inside the bounds."""
    key = f"agents[{i}]"
    if not isinstance(a, dict):
        raise _err(src, key, a, "expected a table with start and goal")
    for k in a:
        if k not in ("id", "start", "goal"):
            raise _err(src, f"{key}.{k}", a[k], "unknown key (known: id, start, goal)")
    for k in ("start", "goal"):
        if k not in a:
            raise ScenarioError(f"{src}: {key}.{k}: missing")
    aid = a.get("id", f"a{i}")
    if not isinstance(aid, str) or not ID_RE.match(aid):
        raise _err(src, f"{key}.id", aid, "expected 1-32 characters of A-Z a-z 0-9 _ -")
    start = _position(src, f"{key}.start", a["start"])
    goal = _position(src, f"{key}.goal", a["goal"])
    for k, p in (("start", start), ("goal", goal)):
        for d in range(3):
            if not bmin[d] <= p[d] <= bmax[d]:
                raise _err(src, f"{key}.{k}", list(p),
                           f"outside the bounds {list(bmin)}..{list(bmax)}")
    return AgentSpec(aid, start, goal)


def _agents(src: str, raw_agents: Any, bmin: tuple[float, ...], bmax: tuple[float, ...],
            r_min: float) -> list[AgentSpec]:
    """The [[agents]] tables: at most MAX_AGENTS, unique ids; all starts, and all goals, at
    least r_min apart."""
    if not isinstance(raw_agents, list) or not raw_agents:
        raise _err(src, "agents", raw_agents, "expected at least one [[agents]] table")
    if len(raw_agents) > MAX_AGENTS:  # before any per-agent work: the checks below grow with n
        raise _err(src, "agents", len(raw_agents), f"a swarm has at most {MAX_AGENTS} agents "
                   "(MAX_AGENTS: the most one Truth message carries)")
    agents = [_agent(src, i, a, bmin, bmax) for i, a in enumerate(raw_agents)]
    dup = sorted(x for x, count in Counter(a.id for a in agents).items() if count > 1)
    if dup:
        raise _err(src, "agents.id", dup[0], "ids must be unique")
    for k in ("start", "goal"):
        pts = np.array([getattr(a, k) for a in agents])
        close = _first_close_pair(pts, r_min)
        if close is not None:
            i, j, gap = close
            raise _err(src, f"agents[{j}].{k}", pts[j].tolist(),
                       f"only {gap:.3f} m from agents[{i}].{k}; must be >= r_min = {r_min}")
    return agents


_NEIGHBOUR_CELLS = tuple(itertools.product((-1, 0, 1), repeat=3))


def _first_close_pair(pts: np.ndarray, r: float) -> tuple[int, int, float] | None:
    """The first pair (i, then j > i, order) of the points ``pts`` [m; shape (n, 3), every
    coordinate within ±MAX_COORD_M] less than ``r`` [m] apart, with its gap [m]; None if
    there is none.

    Only the pairs in neighbouring cells of a grid are measured: cells at least 2 r wide, so a
    pair closer than r is never split over cells further apart, rounding included (the
    cell index is below 1e7). The gap of a pair is computed as ``sqrt(sum((p_i - p_j)**2))``
    in float64, so the verdict is that of measuring every pair."""
    cell = max(2.0 * r, 1e-3)
    keys = [tuple(c) for c in np.floor(pts / cell).astype(np.int64).tolist()]
    members: dict[tuple[int, ...], list[int]] = {}
    for i, key in enumerate(keys):
        members.setdefault(key, []).append(i)
    pairs = sorted((i, j) for i, (x, y, z) in enumerate(keys) for dx, dy, dz in _NEIGHBOUR_CELLS
                   for j in members.get((x + dx, y + dy, z + dz), ()) if j > i)
    if not pairs:
        return None
    ij = np.array(pairs)
    gaps = np.sqrt(((pts[ij[:, 0]] - pts[ij[:, 1]]) ** 2).sum(axis=-1))
    close = np.flatnonzero(gaps < r)
    if not len(close):
        return None
    k = int(close[0])
    return int(ij[k, 0]), int(ij[k, 1]), float(gaps[k])


def _network(src: str, net_raw: Any) -> NetworkSpec:
    """The [network] table of the fast simulator."""
    if not isinstance(net_raw, dict):
        raise _err(src, "network", net_raw, "expected a table")
    for k in net_raw:
        if k not in ("delay_s", "jitter_s", "loss", "seed"):
            raise _err(src, f"network.{k}", net_raw[k],
                       "unknown key (known: delay_s, jitter_s, loss, seed)")
    seed = net_raw.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise _err(src, "network.seed", seed, "expected an integer")
    if not 0 <= seed < 2**63:  # numpy refuses a negative seed; a signed 64-bit int
        raise _err(src, "network.seed", seed, "must be in [0, 2**63)")
    return NetworkSpec(
        delay_s=_number(src, "network.delay_s", net_raw.get("delay_s", 0.0), lo=0.0, hi=10.0),
        jitter_s=_number(src, "network.jitter_s", net_raw.get("jitter_s", 0.0), lo=0.0, hi=10.0),
        loss=_number(src, "network.loss", net_raw.get("loss", 0.0), lo=0.0, hi=0.99),
        seed=seed,
    )


def parse_scenario(data: dict[str, Any], src: str = "<scenario>") -> Scenario:
    """Validate a scenario mapping (as read from TOML) and build a :class:`Scenario`. The
    [planner] table is kept as data: :func:`agent.config.planner_config_for` checks it
    against the planner's settings."""
    if not isinstance(data, dict):
        raise ScenarioError(f"{src}: expected a table at the top level")
    for k in data:
        if k not in _TOP_KEYS:
            raise _err(src, k, data[k], f"unknown key (known: {', '.join(sorted(_TOP_KEYS))})")
    if "version" not in data:
        raise ScenarioError(f"{src}: version: missing (write version = 1)")
    if data["version"] != 1 or isinstance(data["version"], bool):
        raise _err(src, "version", data["version"], "only version 1 scenarios are supported")
    name = data.get("name", Path(src).stem)
    if not isinstance(name, str) or not name:
        raise _err(src, "name", name, "expected a non-empty string")
    r_min = _number(src, "r_min", data.get("r_min", 0.3), lo=0.0, lo_open=True, hi=10.0)
    duration = _number(src, "duration", data.get("duration", 30.0), lo=0.0, lo_open=True,
                       hi=3600.0)
    tol = _number(src, "goal_tolerance", data.get("goal_tolerance", 0.1), lo=0.0, lo_open=True)
    bmin, bmax = _bounds(src, data)
    agents = _agents(src, data.get("agents"), bmin, bmax, r_min)
    planner = _settings_table(src, "planner", data.get("planner", {}))
    network = _network(src, data.get("network", {}))
    plant = _settings_table(src, "plant", data.get("plant", {}))
    return Scenario(name=name, agents=tuple(agents), r_min=r_min, duration=duration,
                    goal_tolerance=tol, bounds_min=bmin, bounds_max=bmax, planner=planner,
                    network=network, source=src, plant=plant)


def load_scenario_file(path: str | Path) -> Scenario:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(f"{p}: cannot read: {exc.strerror}") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{p}: not valid TOML: {exc}") from exc
    return parse_scenario(data, str(p))


# --------------------------------------------------------------------------- presets
def _circle(n: int, radius: float, z: float, phase: float = 0.0) -> list[tuple[float, ...]]:
    return [(radius * math.cos(phase + 2 * math.pi * k / n),
             radius * math.sin(phase + 2 * math.pi * k / n), z) for k in range(n)]


def _build(name: str, starts: list, goals: list, bmin=(-1.8, -1.8, 0.0), bmax=(1.8, 1.8, 2.0),
           duration: float = 30.0) -> Scenario:
    data = {
        "version": 1, "name": name, "r_min": 0.3, "duration": duration, "goal_tolerance": 0.1,
        "bounds": {"min": list(bmin), "max": list(bmax)},
        "agents": [{"id": f"a{i}", "start": [round(c, 6) for c in s],
                    "goal": [round(c, 6) for c in g]}
                   for i, (s, g) in enumerate(zip(starts, goals, strict=True))],
    }
    return parse_scenario(data, f"<preset {name}>")


def paper_4() -> Scenario:
    corners = [(-1.2, -1.2, 1.0), (1.2, -1.2, 1.0), (1.2, 1.2, 1.0), (-1.2, 1.2, 1.0)]
    goals = [corners[(i + 2) % 4] for i in range(4)]
    return _build("paper-4", corners, goals)


def paper_8() -> Scenario:
    pts = _circle(8, 1.5, 1.0)
    return _build("paper-8", pts, [pts[(i + 4) % 8] for i in range(8)])


MIN_SPACING = 0.5  # m between neighbouring starts on a generated circle


def antipodal(n: int) -> Scenario:
    """n agents on a circle (two altitude layers when one circle would be too crowded),
    each flying to the antipodal point; the box grows with n."""
    if n < 2:
        raise ScenarioError(f"antipodal:{n}: need at least 2 agents")
    layers = 1 if 2 * 1.5 * math.sin(math.pi / n) >= MIN_SPACING else 2
    per = math.ceil(n / layers)
    radius = max(1.5, MIN_SPACING / (2 * math.sin(math.pi / per)) if per > 1 else 1.5)
    zs = [1.0] if layers == 1 else [0.7, 1.3]
    starts: list = []
    for li, z in enumerate(zs):
        count = per if li < layers - 1 else n - per * (layers - 1)
        starts += _circle(count, radius, z, phase=(math.pi / per) * li)
    goals = [(-x, -y, z) for x, y, z in starts]
    half = radius + 0.3
    return _build(f"antipodal:{n}", starts, goals, (-half, -half, 0.0), (half, half, 2.0),
                  duration=30.0 + n)


def random_scenario(n: int, seed: int) -> Scenario:
    """n agents with random starts and goals in a box (grown for large n), all starts and all
    goals at least 2 * (r_min + 0.1) m apart, on two altitude bands."""
    if n < 1:
        raise ScenarioError(f"random:{n}:{seed}: need at least 1 agent")
    rng = np.random.default_rng(seed)
    spacing = 0.8
    half = max(1.8, 0.5 * math.sqrt(n) * spacing * 1.6)
    lo, hi = np.array([-half + 0.3, -half + 0.3, 0.5]), np.array([half - 0.3, half - 0.3, 1.5])

    def draw() -> list[np.ndarray]:
        pts: list[np.ndarray] = []
        for _ in range(20000):
            if len(pts) == n:
                break
            p = rng.uniform(lo, hi)
            if all(np.linalg.norm(p - q) >= spacing for q in pts):
                pts.append(p)
        if len(pts) < n:
            raise ScenarioError(f"random:{n}:{seed}: could not place {n} agents")
        return pts

    starts, goals = draw(), draw()
    return _build(f"random:{n}:{seed}", [tuple(p) for p in starts], [tuple(g) for g in goals],
                  (-half, -half, 0.0), (half, half, 2.0), duration=30.0 + n)


PRESETS = {"paper-4": paper_4, "paper-8": paper_8}


def resolve_scenario(spec: str) -> Scenario:
    """A preset name, a generator (``antipodal:N``, ``random:N:SEED``) or a TOML file path."""
    if spec in PRESETS:
        return PRESETS[spec]()
    m = re.fullmatch(r"antipodal:(\d+)", spec)
    if m:
        return antipodal(int(m.group(1)))
    m = re.fullmatch(r"random:(\d+):(\d+)", spec)
    if m:
        return random_scenario(int(m.group(1)), int(m.group(2)))
    p = Path(spec)
    if p.suffix == ".toml" or p.exists():
        return load_scenario_file(p)
    raise ScenarioError(
        f"unknown scenario {spec!r}: use a preset ({', '.join(PRESETS)}), antipodal:N, "
        "random:N:SEED or a path to a .toml file")
