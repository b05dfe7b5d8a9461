"""What every ``swarm`` command line shares: help that shows defaults, the logging flags and
their setup, and the exit codes.

Exit codes (:data:`EXIT_CODES`; the README's table is this one):

- 0: done, and for a flight: every live, unblocked drone arrived with no violation;
- 1: it ran, and the outcome failed (a flight that did not succeed, a failed check);
- 2: refused before it ran: a bad flag, scenario, file or setting, or a peer it cannot reach;
- 3: ``agent``: its vehicle refused or failed to start (arming, offboard, health, takeoff);
- 130: interrupted (Ctrl-C);
- 141: the reader of its output went away (a pipe into ``head``): the rest is not printed.

Logging: ``--log-level`` (``debug``, ``info``, ``warning``, ``error``; default ``info``, or
``$SWARM_LOG_LEVEL``), ``-v`` (debug), ``--log-format text|json`` (or
``$SWARM_LOG_FORMAT``). Text lines carry the time, the level name and the logger; JSON lines
one object each (``time``, ``level``, ``logger``, ``message``, ``exc`` when there is one).
``swarm up`` passes its choice to every process it starts through those variables.
"""

from __future__ import annotations

import argparse
import copy
import json
import logging
import os
import sys
import time
from typing import Any

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_REFUSED = 2
EXIT_VEHICLE = 3
EXIT_INTERRUPTED = 130
EXIT_PIPE = 141  # 128 + SIGPIPE, as a shell shows a process the signal ended
EXIT_CODES = {
    EXIT_OK: "done; a flight: every live, unblocked drone arrived with no violation",
    EXIT_FAILED: "it ran and the outcome failed (a flight that did not succeed)",
    EXIT_REFUSED: "refused before it ran: a bad flag, scenario, file or setting, or a peer "
                  "it cannot reach",
    EXIT_VEHICLE: "agent: its vehicle refused or failed to start (arming, offboard, health, "
                  "takeoff)",
    EXIT_INTERRUPTED: "interrupted (Ctrl-C)",
    EXIT_PIPE: "the reader of its output went away (a pipe into head)",
}

LEVELS = ("debug", "info", "warning", "error")
LEVEL_ENV = "SWARM_LOG_LEVEL"
FORMAT_ENV = "SWARM_LOG_FORMAT"
TEXT_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


class HelpFormatter(argparse.HelpFormatter):
    """Help that ends each option with its default, unless it has none (None, False, an
    empty list) or its text already says it."""

    @staticmethod
    def _shows_default(action: argparse.Action) -> bool:
        default = action.default
        return bool(action.option_strings) and default is not argparse.SUPPRESS and \
            not (default is None or default is False or default == [] or default == "")

    def _format_action(self, action: argparse.Action) -> str:
        if action.help is None and self._shows_default(action):
            action = copy.copy(action)
            action.help = "default: %(default)s"
        return super()._format_action(action)

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if not self._shows_default(action) or "default" in text:
            return text
        return f"{text} (default: %(default)s)"


def parser(prog: str, description: str, **kw: Any) -> argparse.ArgumentParser:
    """An ArgumentParser with :class:`HelpFormatter` and the logging flags."""
    p = argparse.ArgumentParser(prog=prog, description=description,
                                formatter_class=HelpFormatter, **kw)
    add_log_arguments(p)
    return p


def add_log_arguments(p: argparse.ArgumentParser) -> None:
    """``--log-level``, ``-v`` and ``--log-format`` (see the module's text)."""
    g = p.add_argument_group("logging")
    g.add_argument("--log-level", choices=LEVELS, default=None,
                   help=f"the least severe lines logged (default: ${LEVEL_ENV}, else info)")
    g.add_argument("-v", "--verbose", action="store_true", help="log debug lines too")
    g.add_argument("--log-format", choices=("text", "json"), default=None,
                   help=f"text lines or one JSON object a line (default: ${FORMAT_ENV}, "
                   "else text)")


class _StderrHandler(logging.StreamHandler):  # type: ignore[type-arg]
    """A handler that writes to whatever ``sys.stderr`` is when a line is logged (a stream
    replaced after the set-up, as a test harness does, is followed, never a closed one)."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property  # type: ignore[override]
    def stream(self) -> Any:
        return sys.stderr

    @stream.setter
    def stream(self, value: Any) -> None:
        pass


class JsonFormatter(logging.Formatter):
    """One JSON object a line: time (UTC, ISO 8601), level, logger, message[, exc]."""

    def format(self, record: logging.LogRecord) -> str:
        out = {"time": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
               + f".{int(record.msecs):03d}Z", "level": record.levelname,
               "logger": record.name, "message": record.getMessage()}
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out)


def log_choice(args: argparse.Namespace | None = None) -> tuple[str, str]:
    """The level and format chosen by ``args`` (its logging flags, when it has them), else
    the environment, else ``info`` and ``text``; an unknown value in the environment falls
    back to the default rather than ending the process."""
    level = getattr(args, "log_level", None)
    if getattr(args, "verbose", False):
        level = "debug"
    level = level or os.environ.get(LEVEL_ENV, "info").lower()
    fmt = getattr(args, "log_format", None) or os.environ.get(FORMAT_ENV, "text").lower()
    return (level if level in LEVELS else "info", fmt if fmt in ("text", "json") else "text")


def setup_logging(args: argparse.Namespace | None = None) -> None:
    """Configure the root logger as :func:`log_choice` says (replacing any handler), and
    export the choice so the processes this one starts log the same way."""
    level, fmt = log_choice(args)
    handler = _StderrHandler()
    handler.setFormatter(JsonFormatter() if fmt == "json" else logging.Formatter(TEXT_FORMAT))
    logging.basicConfig(level=level.upper(), handlers=[handler], force=True)
    os.environ[LEVEL_ENV], os.environ[FORMAT_ENV] = level, fmt
