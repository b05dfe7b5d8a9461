"""Scenario files: the keys users write, presets, generators, and errors that name the file,
the key and the value."""

import math
import subprocess
import sys

import numpy as np
import pytest

from agent.config import planner_config_for
from protocol.messages import MAX_AGENTS, MAX_COORD_M, Mission, Truth
from protocol.scenario import (
    ScenarioError,
    antipodal,
    load_scenario_file,
    paper_4,
    paper_8,
    parse_scenario,
    random_scenario,
    resolve_scenario,
)

GOOD = """
version = 1
name = "two"
r_min = 0.3
duration = 20.0
goal_tolerance = 0.1
[bounds]
min = [-1.8, -1.8, 0.0]
max = [1.8, 1.8, 2.0]
[[agents]]
id = "left"
start = [-1.2, 0.0, 1.0]
goal  = [1.2, 0.0, 1.0]
[[agents]]
start = [1.2, 0.0, 1.0]
goal  = [-1.2, 0.0, 1.0]
[planner]
v_max = [0.8, 0.8, 0.5]
tilt_deg = 15.0
[network]
delay_s = 0.05
loss = 0.1
seed = 3
"""


def write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_good_file_loads(tmp_path):
    sc = load_scenario_file(write(tmp_path, GOOD))
    assert sc.name == "two" and sc.n == 2
    assert [a.id for a in sc.agents] == ["left", "a1"]
    assert sc.planner == {"v_max": (0.8, 0.8, 0.5), "tilt_deg": 15.0}
    assert sc.network.delay_s == 0.05 and sc.network.loss == 0.1 and sc.network.seed == 3
    assert resolve_scenario(str(tmp_path / "s.toml")).name == "two"


@pytest.mark.parametrize(
    ("edit", "key", "value"),
    [
        (("version = 1", "version = 2"), "version", "2"),
        (("r_min = 0.3", "r_min = -1"), "r_min", "-1"),
        (("duration = 20.0", 'duration = "long"'), "duration", "'long'"),
        (("goal  = [1.2, 0.0, 1.0]", "goal  = [9.0, 0.0, 1.0]"), "agents[0].goal", "9.0"),
        (("start = [1.2, 0.0, 1.0]", "start = [-1.1, 0.0, 1.0]"), "agents[1].start", "-1.1"),
        (("goal  = [1.2, 0.0, 1.0]", "goal  = [1.2, 0.0]"), "agents[0].goal", "[1.2, 0.0]"),
        (("tilt_deg = 15.0", "tilt = 15.0"), "planner.tilt", "15.0"),
        (("loss = 0.1", "loss = 1.5"), "network.loss", "1.5"),
        (("seed = 3", "sed = 3"), "network.sed", "3"),
        (("seed = 3", "seed = -1"), "network.seed", "-1"),  # on main: a numpy traceback
        (("seed = 3", "seed = 9223372036854775808"), "network.seed", "9223372036854775808"),
        (('name = "two"', 'name = "two"\ncolour = "red"'), "colour", "'red'"),
        (('id = "left"', 'id = "has space"'), "agents[0].id", "'has space'"),
        (("max = [1.8, 1.8, 2.0]", "max = [1.8, 1.8, -1.0]"), "bounds.max[2]", "-1.0"),
    ],
)
def test_errors_name_file_key_and_value(tmp_path, edit, key, value):
    old, new = edit
    assert old in GOOD
    p = write(tmp_path, GOOD.replace(old, new, 1))
    with pytest.raises(ScenarioError) as info:
        # the [planner] table is checked against the planner's settings when a flight's
        # planner settings are made from it (the launcher does that before it starts)
        planner_config_for(load_scenario_file(p))
    msg = str(info.value)
    assert str(p) in msg and key in msg and value in msg, msg


@pytest.mark.parametrize(
    ("line", "key", "value"),
    [
        ("n_ctrl = 6.5", "planner.n_ctrl", "6.5"),
        ("q = 1.0", "planner.q", "1.0"),
        ("q = [1.0, 1.0]", "planner.q", "[1.0, 1.0]"),
        ('guard_face = 3', "planner.guard_face", "3"),
        ("deadlock_escalate = 1", "planner.deadlock_escalate", "1"),
        ("h = true", "planner.h", "True"),
        ('guard_face = "nearest"', "planner", "guard_face"),  # PlannerConfig.validate
        ("h = -0.2", "planner", "-0.2"),
        ("n_ctrl = 40", "planner", "settings: n_ctrl"),  # plans the wire refuses
        ("n_samples = 400", "planner", "settings: n_samples * h"),
    ],
)
def test_an_ill_typed_or_invalid_planner_setting_is_refused(tmp_path, line, key, value):
    p = write(tmp_path, GOOD.replace("tilt_deg = 15.0", line, 1))
    sc = load_scenario_file(p)  # the table is data until the planner's settings are made
    with pytest.raises(ScenarioError) as info:
        planner_config_for(sc)
    msg = str(info.value)
    assert str(p) in msg and key in msg and value in msg, msg


def test_network_seeds_at_the_bounds_load_and_seed_a_generator(tmp_path):
    for seed in (0, 2**63 - 1):
        sc = load_scenario_file(write(tmp_path, GOOD.replace("seed = 3", f"seed = {seed}")))
        assert sc.network.seed == seed
        assert np.random.default_rng(sc.network.seed).integers(0, 10) in range(10)


def test_the_planner_table_overrides_the_planner_settings(tmp_path):
    cfg = planner_config_for(load_scenario_file(write(tmp_path, GOOD.replace(
        "tilt_deg = 15.0", "tilt_deg = 15\nn_ctrl = 7", 1))))
    assert cfg.v_max == (0.8, 0.8, 0.5) and cfg.tilt_deg == 15.0
    assert isinstance(cfg.tilt_deg, float) and cfg.n_ctrl == 7
    assert cfg.bounds_max == (1.8, 1.8, 2.0) and cfg.r_min == 0.3


def test_the_scenario_format_does_not_import_the_services():
    code = ("import sys, protocol.scenario; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in "
            "('agent', 'coordinator', 'sim', 'dashboard', 'faults')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "[]", out


def test_the_first_pair_too_close_is_named_with_its_gap(tmp_path):
    agents = "".join(f'[[agents]]\nstart = [{x}, 0.0, 1.0]\ngoal = [{x}, 1.0, 1.0]\n'
                     for x in (-1.0, 0.5, -0.9, 0.6))  # pairs (0, 2) and (1, 3) too close
    p = write(tmp_path, "version = 1\nr_min = 0.3\n" + agents)
    with pytest.raises(ScenarioError) as info:
        load_scenario_file(p)
    msg = str(info.value)
    assert "agents[2].start = [-0.9, 0.0, 1.0]: only 0.100 m from agents[0].start" in msg, msg


def test_not_toml_and_missing_file(tmp_path):
    p = write(tmp_path, "version = = 1")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario_file(p)
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario_file(tmp_path / "nope.toml")
    with pytest.raises(ScenarioError, match="unknown scenario"):
        resolve_scenario("paper-9")


def test_presets_match_the_paper():
    p4 = paper_4()
    assert p4.n == 4
    assert np.allclose(np.abs(p4.starts()), [1.2, 1.2, 1.0])
    assert np.allclose(p4.goals(), -p4.starts() * [1, 1, -1])  # diagonally opposite
    p8 = paper_8()
    assert p8.n == 8
    r = np.linalg.norm(p8.starts()[:, :2], axis=1)
    assert np.allclose(r, 1.5) and np.allclose(p8.starts()[:, 2], 1.0)
    assert np.allclose(p8.goals()[:, :2], -p8.starts()[:, :2])  # antipodal


@pytest.mark.parametrize("n", [2, 12, 16, 24, 32, 64])
def test_antipodal_respects_box_and_spacing(n):
    sc = antipodal(n)
    _check_layout(sc)
    assert np.allclose(sc.goals()[:, :2], -sc.starts()[:, :2])


@pytest.mark.parametrize(("n", "seed"), [(16, 1), (16, 5), (32, 2), (64, 3)])
def test_random_respects_box_and_spacing_and_is_seeded(n, seed):
    sc = random_scenario(n, seed)
    _check_layout(sc)
    again = random_scenario(n, seed)
    assert np.array_equal(sc.starts(), again.starts())
    assert not np.array_equal(sc.starts(), random_scenario(n, seed + 1).starts())


def _check_layout(sc):
    lo, hi = np.array(sc.bounds_min), np.array(sc.bounds_max)
    for pts in (sc.starts(), sc.goals()):
        assert np.all(pts >= lo) and np.all(pts <= hi)
        d = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
        d[np.diag_indices(len(pts))] = math.inf
        assert d.min() >= 0.5 - 1e-5  # generators keep >= 0.5 m (r_min 0.3 plus margin)


def _grid_agents(n, step=0.5):
    """n [[agents]] tables on a 20 x 20 x k grid ``step`` [m] apart, each hovering in place."""
    pts = [(step * (i % 20), step * (i // 20 % 20), step * (i // 400)) for i in range(n)]
    return [{"id": f"a{i}", "start": list(p), "goal": list(p)} for i, p in enumerate(pts)]


def _grid(n, step=0.5):
    return {"version": 1, "bounds": {"min": [-1.0, -1.0, -1.0], "max": [20.0, 20.0, 20.0]},
            "agents": _grid_agents(n, step)}


def test_more_agents_than_a_truth_message_carries_are_refused_before_any_is_read():
    assert MAX_AGENTS == 256
    sc = parse_scenario(_grid(256), "big.toml")
    truth = Truth(sender="sim", seq=1, stamp_ns=1, positions_m=sc.starts(),
                  velocities_m_s=np.zeros((sc.n, 3)), ids=tuple(a.id for a in sc.agents),
                  min_distance_m=0.5, violations=0, failsafe=(False,) * sc.n, sim_time_s=0.0)
    assert sc.n == 256 and truth.positions_m.shape == (256, 3)
    with pytest.raises(ScenarioError) as info:
        parse_scenario(_grid(257), "big.toml")
    assert str(info.value) == ("big.toml: agents = 257: a swarm has at most 256 agents "
                               "(MAX_AGENTS: the most one Truth message carries)")
    assert info.value.field == "agents"
    # the count is checked first: 6430 tables that are not even agents are refused for it
    with pytest.raises(ScenarioError, match=r"agents = 6430: a swarm has at most 256 agents"):
        parse_scenario({**_grid(1), "agents": ["not a table"] * 6430}, "big.toml")
    with pytest.raises(ScenarioError, match=r"<preset antipodal:257>: agents = 257"):
        antipodal(257)


@pytest.mark.parametrize(
    ("edit", "key", "value"),
    [
        (("min = [-1.8, -1.8, 0.0]", "min = [-1e6, -1.8, 0.0]"), "bounds.min[0]", "-1000000.0"),
        (("max = [1.8, 1.8, 2.0]", "max = [1.8, 1.8, 1e6]"), "bounds.max[2]", "1000000.0"),
        (("max = [1.8, 1.8, 2.0]", "max = [1.8, 10000.001, 2.0]"), "bounds.max[1]",
         "10000.001"),
        (("start = [1.2, 0.0, 1.0]", "start = [1e6, 0.0, 1.0]"), "agents[1].start[0]",
         "1000000.0"),
        (("goal  = [1.2, 0.0, 1.0]", "goal  = [1.2, -1e6, 1.0]"), "agents[0].goal[1]",
         "-1000000.0"),
    ],
)
def test_a_coordinate_beyond_what_a_message_carries_is_refused(tmp_path, edit, key, value):
    old, new = edit
    assert old in GOOD
    p = write(tmp_path, GOOD.replace(old, new, 1))
    with pytest.raises(ScenarioError) as info:
        load_scenario_file(p)
    assert str(info.value) == (f"{p}: {key} = {value}: must be within ±10000 m (MAX_COORD_M: "
                               "the largest coordinate a message carries)")
    assert info.value.field == key


def test_bounds_at_the_coordinate_limit_give_missions_the_coordinator_can_send(tmp_path):
    assert MAX_COORD_M == 10_000.0
    p = write(tmp_path, GOOD.replace("min = [-1.8, -1.8, 0.0]", "min = [-1e4, -1e4, 0.0]")
              .replace("max = [1.8, 1.8, 2.0]", "max = [1e4, 1e4, 1e4]")
              .replace("goal  = [1.2, 0.0, 1.0]", "goal  = [1e4, 0.0, 1e4]"))
    sc = load_scenario_file(p)
    a = sc.agents[0]
    m = Mission(sender="coordinator", seq=0, stamp_ns=0, goal_m=np.asarray(a.goal),
                start_m=np.asarray(a.start), r_min_m=sc.r_min,
                bounds_min_m=np.asarray(sc.bounds_min), bounds_max_m=np.asarray(sc.bounds_max))
    assert m.goal_m.tolist() == [1e4, 0.0, 1e4] and m.bounds_min_m.tolist() == [-1e4, -1e4, 0.0]


def test_duplicate_ids_name_the_first_in_sorted_order():
    data = _grid(200)
    for i, aid in ((7, "b"), (150, "b"), (3, "a1"), (199, "a1")):  # a1 is also agents[1]'s
        data["agents"][i]["id"] = aid
    with pytest.raises(ScenarioError) as info:
        parse_scenario(data, "dup.toml")
    assert str(info.value) == "dup.toml: agents.id = 'a1': ids must be unique"


def _every_pair_verdict(data, src):
    """What the spacing rule says when every pair is measured at once: the message of the
    first pair (i, then j > i) closer than r_min, starts before goals; None if none is."""
    r = data.get("r_min", 0.3)
    for k in ("start", "goal"):
        pts = np.array([a[k] for a in data["agents"]], dtype=float)
        gaps = np.sqrt(((pts[:, None, :] - pts[None, :, :]) ** 2).sum(axis=-1))
        close = np.argwhere(np.triu(gaps < r, 1))
        if len(close):
            i, j = (int(x) for x in close[0])
            return (f"{src}: agents[{j}].{k} = {pts[j].tolist()!r}: only {gaps[i, j]:.3f} m "
                    f"from agents[{i}].{k}; must be >= r_min = {r}")
    return None


def _verdict(data, src):
    try:
        parse_scenario(data, src)
    except ScenarioError as exc:
        return str(exc)
    return None


def _layouts():
    """The presets and generators as data, and scenarios crafted to sit at the threshold."""
    made = [paper_4(), paper_8(), *(antipodal(n) for n in (2, 12, 16, 64, 256)),
            *(random_scenario(n, seed) for n, seed in ((16, 1), (32, 2), (64, 3)))]
    out = [(sc.source, sc.to_dict()) for sc in made]
    r, below = 0.3, math.nextafter(0.3, 0.0)
    crafted = {  # starts; each goal is its start mirrored through the z axis
        "exactly r_min apart": [(0.0, 0.0, 1.0), (0.3, 0.0, 1.0)],
        "one ulp closer": [(0.0, 0.0, 1.0), (below, 0.0, 1.0)],
        "diagonal across a cell corner": [(0.599, 0.599, 0.599), (0.601, 0.601, 0.601)],
        "straddling a cell face": [(0.5999, -1.0, 1.0), (0.8998, -1.0, 1.0), (1.5, 1.0, 1.0)],
        "three in a row, the later pair closer": [(-1.0, 0, 1.0), (-0.71, 0, 1.0),
                                                  (-0.5, 0, 1.0), (-0.49, 0, 1.0)],
        "on the box corners": [(-1.8, -1.8, 0.0), (-1.8 + below, -1.8, 0.0), (1.8, 0.8, 2.0)],
    }
    for name, pts in crafted.items():
        agents = [{"id": f"a{i}", "start": list(p), "goal": [-p[0], -p[1], p[2]]}
                  for i, p in enumerate(pts)]
        out.append((name, {"version": 1, "r_min": r, "agents": agents}))
    return out


@pytest.mark.parametrize("r_min", [0.3, 0.5, 0.6, 1.0, 2.5])
def test_the_spacing_rule_is_that_of_measuring_every_pair(r_min):
    """Presets, generators and crafted near-threshold pairs at several r_min: the same
    verdict, word for word, as measuring every pair at once."""
    refused = []
    for src, layout in _layouts():
        data = {**layout, "r_min": r_min}
        want = _every_pair_verdict(data, src)
        assert _verdict(data, src) == want, src
        if want is not None:
            refused.append(src)
    assert len(refused) == {0.3: 4, 0.5: 8, 0.6: 9, 1.0: 13, 2.5: 15}[r_min], refused
    if r_min == 0.3:  # the presets and generators pass; the pairs below r_min do not
        assert refused == ["one ulp closer", "diagonal across a cell corner",
                           "straddling a cell face", "three in a row, the later pair closer"]


def test_the_spacing_rule_on_random_crowds_matches_measuring_every_pair():
    rng = np.random.default_rng(7)
    refused = 0
    for trial in range(300):
        n = int(rng.integers(2, 60))
        r = float(rng.choice([0.05, 0.3, 1.0, 3.0]))
        scale = float(rng.uniform(0.5, 3.0)) * r * n ** (1 / 3)
        pts = rng.uniform(-scale, scale, (n, 3)).round(int(rng.integers(1, 4)))
        data = {"version": 1, "r_min": r,
                "bounds": {"min": [-200.0] * 3, "max": [200.0] * 3},
                "agents": [{"id": f"a{i}", "start": p.tolist(), "goal": p.tolist()}
                           for i, p in enumerate(pts)]}
        want = _every_pair_verdict(data, f"crowd-{trial}")
        assert _verdict(data, f"crowd-{trial}") == want
        refused += want is not None
    assert 100 <= refused <= 280, refused  # both verdicts well represented
