"""The command line every service shares: defaults in --help, the logging flags and their
lines, the exit codes, the version, one-line connection errors, paths from the caller's
folder."""

from __future__ import annotations

import argparse
import json
import logging
import subprocess
import sys

import pytest

from protocol.commandline import EXIT_CODES, log_choice, parser, setup_logging
from protocol.session import zenoh_reason


def test_help_shows_each_default_once() -> None:
    p = parser("x", "a test")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--rate", type=float, default=10.0, help="frames a second")
    p.add_argument("--mode", default="auto", help="auto or on (default auto)")
    p.add_argument("--name", help="no default here")
    text = p.format_help().split("logging:")[0]
    assert "--port PORT           default: 8000\n" in text
    assert "frames a second (default: 10.0)\n" in text
    assert "auto or on (default auto)\n" in text  # said once
    assert "no default here\n" in text and text.count("default") == 4


def test_log_flags_and_environment_choose_level_and_format(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    p = parser("x", "a test")
    monkeypatch.delenv("SWARM_LOG_LEVEL", raising=False)
    monkeypatch.delenv("SWARM_LOG_FORMAT", raising=False)
    assert log_choice(p.parse_args([])) == ("info", "text")
    assert log_choice(p.parse_args(["-v"])) == ("debug", "text")
    assert log_choice(p.parse_args(["--log-level", "error", "--log-format", "json"])) == \
        ("error", "json")
    monkeypatch.setenv("SWARM_LOG_LEVEL", "WARNING")
    assert log_choice(argparse.Namespace()) == ("warning", "text")
    monkeypatch.setenv("SWARM_LOG_LEVEL", "loud")  # unknown: the default, not an exit
    assert log_choice(None) == ("info", "text")


def test_json_log_lines_parse_and_name_the_level(capsys, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setenv("SWARM_LOG_LEVEL", "info")  # restored after the test, as is:
    monkeypatch.setenv("SWARM_LOG_FORMAT", "text")  # setup_logging exports its choice
    setup_logging(parser("x", "t").parse_args(["--log-format", "json"]))
    try:
        logging.getLogger("agent.test").warning("brake %d", 3)
        logging.getLogger("agent.test").debug("not shown")
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1
        line = json.loads(lines[0])
        assert line["level"] == "WARNING" and line["logger"] == "agent.test"
        assert line["message"] == "brake 3" and line["time"].endswith("Z")
        monkeypatch.setenv("SWARM_LOG_FORMAT", "text")  # the first call exported json
        setup_logging(parser("x", "t").parse_args([]))
        logging.getLogger("sim").info("step")
        assert " INFO sim: step" in capsys.readouterr().err
    finally:
        logging.basicConfig(force=True, handlers=[logging.NullHandler()])


def test_exit_codes_are_the_readme_table() -> None:
    from pathlib import Path
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    for code in EXIT_CODES:
        assert f"\n| {code} | " in readme


def test_a_zenoh_connect_failure_is_one_line_without_rust_paths() -> None:
    raw = ("Unable to connect to any of [Single(tcp/127.0.0.1:1)]!  at /root/.cargo/git/"
           "checkouts/zenoh-9c599d5ef3e0480e/cc83980/zenoh/src/net/runtime/orchestrator.rs:447.")
    text = zenoh_reason(Exception(raw))
    assert ".rs" not in text and "\n" not in text and "tcp/127.0.0.1:1" in text
    assert "is a router listening there?" in text


def test_version_and_a_coordinator_without_router(tmp_path) -> None:  # type: ignore[no-untyped-def]
    run = [sys.executable, "-m", "coordinator.cli"]
    out = subprocess.run([*run, "--version"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.startswith("swarm 0.")
    bad = subprocess.run([*run, "coordinator", "paper-4", "--zenoh-connect",
                          "tcp/127.0.0.1:1"], capture_output=True, text=True, timeout=60,
                         cwd=tmp_path)
    assert bad.returncode == 2
    assert len(bad.stderr.strip().splitlines()) == 1 and ".rs:" not in bad.stderr


@pytest.mark.parametrize("flag", ["--json", "--logs", "--credentials"])
def test_swarm_up_paths_are_from_the_caller_s_folder(flag, tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from coordinator import launcher

    seen: dict[str, str] = {}
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(launcher, "up", lambda args, stop: seen.update(vars(args)) or 0)
    assert launcher.main(["paper-4", flag, "here/x"]) == 0
    assert seen[flag.lstrip("-")] == str(tmp_path / "here" / "x")


def test_plan_batches_is_one_flag_with_one_meaning_in_every_service() -> None:
    """`--plan-batches` names which plan batches a service uses, with the same values in the
    agent, the router and `swarm up` (which adds `auto`: on from its size on); the router's
    interval is a flag of its own."""
    from agent.__main__ import build_parser as agent_parser
    from coordinator.launcher import build_parser as up_parser
    from protocol.router import build_parser as router_parser

    def choices(p: argparse.ArgumentParser) -> list[str]:
        action = next(a for a in p._actions if "--plan-batches" in a.option_strings)
        return list(action.choices or [])

    assert sorted(choices(agent_parser())) == sorted(choices(router_parser())) == \
        ["near", "off", "on"]
    assert sorted(choices(up_parser())) == ["auto", "near", "off", "on"]
    assert router_parser().parse_args(["--plan-batches", "near"]).batch_interval == 0.1
    assert agent_parser().parse_args(["--id", "a0"]).plan_batches == "off"


def test_a_reader_that_goes_away_ends_the_command_quietly() -> None:
    """`swarm ... | head`: the pipe's reader closed before the first line was written; the
    command ends with 141 and no traceback."""
    proc = subprocess.Popen([sys.executable, "-m", "coordinator.cli", "simulate", "paper-4"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()  # before the child has imported anything, let alone printed
    err = proc.stderr.read()
    assert proc.wait(timeout=60) == 141, err
    assert "Traceback" not in err and "BrokenPipe" not in err, err
