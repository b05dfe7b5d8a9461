"""The bench (bench/, run from a source checkout): its tables as text and Markdown, the
report's header, the swarm part's verdict lines, the CPU thieves, and `swarm bench` reaching
the checkout's bench from the console script."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bench.tables import Table
from coordinator.swarm import ROOT


def test_bench_table_names_the_swarm_sizes_each_verdict_is_of() -> None:
    from bench.swarm import format_tables

    def row(n: int, batch: bool, ok: bool, sched: str = "batch") -> dict[str, object]:
        return {"agents": n, "plan_batches": batch, "agent_sched": sched, "success": True,
                "real_time_ok": ok, "arrived": n, "missed_periods_pct": 0.0 if ok else 2.1,
                "failsafe_brakes": 0 if ok else 9}

    text = format_tables(None, [row(8, False, True), row(32, False, True), row(64, False, False),
                                row(48, True, False), row(64, True, False),
                                row(64, True, True, "normal")])
    assert "largest real-time swarm that succeeded, plans direct: 32 (of 8, 32, 64)" in text
    # the normal-policy baseline is not counted: the batched rows of the default had none
    assert "largest real-time swarm that succeeded, plans batched: none (of 48, 64)" in text
    # the < 1 % missed criterion alone, failsafe brakes aside
    assert ("largest swarm that succeeded with < 1 % missed periods, plans direct: 32 "
            "(of 8, 32, 64)") in text
    edge = {"agents": 64, "plan_batches": True, "agent_sched": "batch", "success": True,
            "real_time_ok": False, "arrived": 64, "missed_periods_pct": 0.38,
            "failsafe_brakes": 4}
    text = format_tables(None, [row(48, True, True), edge])
    assert "largest swarm that succeeded with < 1 % missed periods, plans batched: 64" in text
    assert "largest real-time swarm that succeeded, plans batched: 48 (of 48, 64)" in text


def test_bench_headroom_rows_are_reported_apart_from_the_largest_swarm() -> None:
    from bench.swarm import format_tables

    base = {"agents": 64, "plan_batches": True, "agent_sched": "batch", "success": True,
            "arrived": 64}
    quiet = {**base, "real_time_ok": True, "missed_periods_pct": 0.0, "failsafe_brakes": 0}
    taken = {**base, "real_time_ok": False, "missed_periods_pct": 0.33, "failsafe_brakes": 7,
             "cpu_taken_asked": 0.25, "cpu_taken_cores": 0.249, "cpu_count": 2}
    lost = {**taken, "cpu_taken_asked": 0.5, "cpu_taken_cores": None, "real_time_ok": True,
            "missed_periods_pct": 0.0, "failsafe_brakes": 0}
    text = format_tables(None, [quiet, taken, lost])
    lines = text.splitlines()
    rows = [ln for ln in lines if ln.lstrip().startswith("64 ")]
    assert [r.split()[3] for r in rows] == ["0.00", "0.25", "-"]  # the taken column
    # a failed headroom row does not make the largest real-time swarm smaller
    assert "plans batched: 64 (of 64)" in text
    assert ("headroom: 64 agents, plans batched, 0.25 of 2 cores taken by CPU thieves (asked "
            "0.25): 0.33 % missed periods (< 1 %: yes), 7 failsafe brakes: not real time"
            in lines)
    assert any(ln.startswith("headroom: 64 agents, plans batched, an unmeasured share of 2 "
                             "cores") and ln.endswith(": real time") for ln in lines)


def test_cpu_thieves_take_the_cpu_they_are_asked_for_and_end_with_the_block() -> None:
    from bench.cpu_thief import steal_cpu

    with steal_cpu(0.3, thieves=2) as taken:
        time.sleep(2.0)
    # each thief measured its own CPU time over its wall time: 0.15 cores each, made up
    # after any hold-up (up to 50 ms), so on a loaded machine too
    assert taken.cores is not None and 0.2 <= taken.cores <= 0.4, taken
    assert len(taken.nice) == 2
    if os.geteuid() == 0:
        assert taken.nice == [-10, -10]  # ahead of the swarm
    with pytest.raises(ValueError, match=r"cores 2\.5"):
        with steal_cpu(2.5):
            pass


def test_a_table_is_the_same_cells_as_text_and_as_markdown() -> None:
    t = Table(("path", "median ms"), [("router", "0.250"), ("peer | peer", "0.125")],
              title="plan latency", align="l", notes=("note one",))
    assert t.text().splitlines() == [
        "plan latency",
        "path         median ms",
        "-----------  ---------",
        "router           0.250",
        "peer | peer      0.125",
        "note one"]
    assert t.markdown().splitlines() == [
        "plan latency", "",
        "| path | median ms |",
        "| :--- | ---: |",
        "| router | 0.250 |",
        "| peer \\| peer | 0.125 |",
        "", "- note one"]


def test_the_sim_rows_are_the_real_time_factors_on_paper_8_and_256_drones() -> None:
    from bench.simulator import LARGE_TARGET, REALTIME_FACTOR_TARGET, sim_table

    assert REALTIME_FACTOR_TARGET == 40.0 and LARGE_TARGET == 1.0
    p8 = {"scenario": "paper-8", "agents": 8, "sim_time_s": 10.5, "realtime_factor_median": 41.0,
          "realtime_factor_min": 38.0, "target": 40.0, "success": True}
    big = {"scenario": "random:256:1", "agents": 256, "sim_time_s": 30.2,
           "realtime_factor_median": 0.8, "realtime_factor_min": 0.8, "target": 1.0,
           "success": True}
    text = sim_table({**p8, "rows": [p8, big]}).markdown()
    assert "| paper-8 | 8 | 10.5 | 41.0x | 38.0x | >= 40x | met |" in text
    assert "| random:256:1 | 256 | 30.2 | 0.8x | 0.8x | >= 1x | missed |" in text
    assert "real-time factor (median)" in text
    assert "| missed |" in sim_table({**p8, "realtime_factor_median": 12.0}).markdown()


def test_the_cpu_model_is_the_first_model_name_of_cpuinfo(tmp_path: Path) -> None:
    from bench.provenance import cpu_model

    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nvendor_id\t: GenuineIntel\n"
                    "model name\t: Intel(R) Xeon(R) CPU @ 2.20GHz\n\nprocessor\t: 1\n"
                    "model name\t: Intel(R) Xeon(R) CPU @ 2.20GHz\n")
    assert cpu_model(info) == "Intel(R) Xeon(R) CPU @ 2.20GHz"
    assert cpu_model(tmp_path / "none")  # the platform's answer, never empty


def test_the_markdown_report_has_its_header_then_the_parts(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``--markdown`` writes the date, CPU, cores, Python, code version, what ran and how to
    regenerate it, then each part's tables; atomically (no temporary file is left)."""
    import platform

    import bench.run as run
    from bench.__main__ import build_parser
    from bench.markdown import Part
    from bench.provenance import cpu_model

    def fake_sim(args: argparse.Namespace) -> run.Outcome:
        table = Table(("scenario", "real-time factor (median)"), [("paper-8", "30.0x")])
        return {"sim": {"realtime_factor_median": 30.0}}, Part("Fast simulator", "speed", [table])

    monkeypatch.setattr(run, "RUNNERS", {**run.RUNNERS, "sim": fake_sim})
    out = tmp_path / "docs" / "benchmarks.md"
    argv = ["--quick", "--only", "sim", "--markdown", str(out)]
    assert run.run_bench(build_parser().parse_args(argv), command="swarm bench --quick") == 0
    text = out.read_text()
    lines = text.splitlines()
    assert lines[0] == "# Benchmarks" and "make bench" in lines[2]
    assert f"- CPU: {cpu_model()}" in lines
    assert f"- cores: {os.cpu_count()}" in lines
    assert any(ln.startswith(f"- Python: {platform.python_version()}") for ln in lines)
    assert any(ln.startswith("- code: bvc-swarm ") for ln in lines)
    assert "- command: `swarm bench --quick`" in lines
    assert "- parts run: sim" in lines and "- parts not run: planner, envelope, swarm, faults" in lines
    assert any(ln.startswith("- mode: quick") for ln in lines)
    assert text.index("## Fast simulator") < text.index("| paper-8 | 30.0x |")
    assert [p.name for p in out.parent.iterdir()] == ["benchmarks.md"]


def test_the_code_version_has_the_git_description_in_a_checkout() -> None:
    from bench.provenance import code_version, git_describe

    described = git_describe()
    if described is None:
        pytest.skip(reason="not a git checkout (CI runs in a clone)")
    assert code_version().endswith(f", git {described}")


def test_swarm_bench_reaches_the_checkout_bench_from_an_editable_install(tmp_path: Path) -> None:
    """The console script of an editable install imports the product packages through the
    install's finder, never the checkout's root: stand in for it by loading coordinator and
    protocol by location only, from a folder without bench/."""
    load = (
        "import importlib.util, sys\n"
        f"root = {str(ROOT)!r}\n"
        "sys.path = [p for p in sys.path if p not in ('', root)]\n"
        "for name in ('protocol', 'coordinator'):\n"
        "    spec = importlib.util.spec_from_file_location(name, f'{root}/{name}/__init__.py',"
        " submodule_search_locations=[f'{root}/{name}'])\n"
        "    mod = importlib.util.module_from_spec(spec); sys.modules[name] = mod\n"
        "    spec.loader.exec_module(mod)\n"
        "from coordinator.cli import main\n"
        "sys.exit(main(['bench', '--help']))\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run([sys.executable, "-c", load], capture_output=True, text=True,
                          cwd=tmp_path, env=env, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("usage: swarm bench") and "--markdown" in proc.stdout


def test_a_figure_title_says_what_the_run_flew() -> None:
    from types import SimpleNamespace

    from sim.plot import run_title

    run = SimpleNamespace(termination_time_s=9.671, min_distance_m=0.4361)
    assert run_title(run, "paper-8") == "paper-8: T = 9.67 s, min distance 0.436 m"
    unfinished = SimpleNamespace(termination_time_s=None, min_distance_m=0.5)
    assert run_title(unfinished, "x") == "x: T = nan s, min distance 0.500 m"


def test_the_dashboard_caption_goes_on_a_strip_below_the_screenshot() -> None:
    import io

    from PIL import Image

    from bench.figures import _captioned

    shot = io.BytesIO()
    Image.new("RGB", (400, 300), "gray").save(shot, format="PNG")
    out = Image.open(io.BytesIO(_captioned(shot.getvalue(), ["line one", "line two"])))
    assert out.size == (400, 300 + 12 + 2 * 26)
    assert out.getpixel((200, 150)) == (128, 128, 128)  # the screenshot is untouched


PNG = b"\x89PNG\r\n\x1a\n"


def test_the_solver_and_scale_plots_draw_the_rows_they_are_given(tmp_path: Path) -> None:
    """Both plots are PNG files written atomically; a row without a figure is left out."""
    from bench.plots import scale_plot, solver_plot

    rows = [{"neighbours_in_conflict": k, "step_ms_median": 0.1 * k, "daqp_ms_median": 0.02 * k,
             "daqp_warm_ms_median": None, "clarabel_ms_median": 0.2 * k,
             "casadi_qpoases_ms_median": 0.25 * k} for k in (1, 3, 7, 15)]
    assert solver_plot(rows, tmp_path / "img" / "solvers.png").read_bytes()[:8] == PNG
    scale = [{"agents": n, "density": True, "plan_mode": m, "messages_per_s": 10.0 + n / 8,
              "plans_received_per_s": 5.0 * n, "agent_ms_per_period": 3.5}
             for n in (8, 16, 32, 64) for m in ("on", "near")]
    scale += [{"agents": n, "plan_batches": n > 32, "missed_periods_pct": n / 10}
              for n in (8, 16, 32, 48, 64)]
    scale.append({"agents": 64, "plan_batches": True, "cpu_taken_asked": 0.5,
                  "missed_periods_pct": 50.0})  # a headroom row: not on the curve
    assert scale_plot(scale, tmp_path / "scale.png").read_bytes()[:8] == PNG
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["img", "scale.png", "solvers.png"]


def test_the_swarm_and_faults_parts_print_and_report_their_tables(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    import bench.swarm
    import faults.scorecard
    from bench.__main__ import build_parser
    from bench.run import run_bench

    latency = {"rows": [{"path": "client -> router -> client", "sent": 300, "received": 300,
                         "median_ms": 0.4, "p99_ms": 1.2, "max_ms": 2.0}]}
    scale = [{"agents": 8, "plan_batches": False, "agent_sched": "batch", "success": True,
              "real_time_ok": True, "arrived": 8, "missed_periods_pct": 0.0,
              "failsafe_brakes": 0, "scenario": "paper-8"}]
    asked: dict[str, object] = {}
    monkeypatch.setattr(bench.swarm, "bench_latency", lambda n_msgs: latency)
    monkeypatch.setattr(bench.swarm, "bench_scale",
                        lambda **kw: asked.update(kw) or scale)
    monkeypatch.setattr(faults.scorecard, "run_for_bench", lambda quick: [])
    out = tmp_path / "bench.md"
    args = build_parser().parse_args(["--quick", "--only", "faults", "--only", "swarm",
                                      "--markdown", str(out), "--json", str(tmp_path / "b.json")])
    assert run_bench(args) == 0
    assert asked["ns"] == (8, 16) and asked["headroom"] == ()
    printed = capsys.readouterr().out
    assert "largest real-time swarm that succeeded, plans direct: 8 (of 8)" in printed
    text = out.read_text()
    assert "| client -> router -> client | 300/300 | 0.400 | 1.200 | 2.000 |" in text
    assert "- largest real-time swarm that succeeded, plans direct: 8 (of 8)" in text
    assert "](img/scale.png)" in text  # the scale curve, drawn beside the report
    assert (tmp_path / "img" / "scale.png").read_bytes()[:8] == PNG
    # the scorecard could not run here: no section, and the header says so
    assert "## Fault scorecard" not in text
    assert "- parts run: swarm" in text and "- parts not run: planner, sim, envelope, faults" in text
