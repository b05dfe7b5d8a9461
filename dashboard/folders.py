"""The dashboard's two folders, read with bounds: run reports (``*.json`` in ``report_dir``)
and scenarios (``*.toml`` in ``scenario_dir``), and what ``POST /api/scenario`` may start.

Every file is read through :func:`read_bounded` (regular files only, at most a stated size)
and parsed with its nesting depth limited; a file that fails is listed with a reason that
names the file and the rule it broke, never what it holds. A :class:`ScenarioListing` keeps
each listed scenario file's entry until the file changes, so listing the folder again reads
and parses only the files that changed. A scenario request is a preset,
a generator with at most :data:`MAX_GENERATED_AGENTS` agents, or the *name* of a file in
the scenario folder: no path is ever read on a request's say-so.
"""

from __future__ import annotations

import functools
import heapq
import json
import os
import re
import stat
import threading
import tomllib
from pathlib import Path
from typing import Any

from protocol.scenario import PRESETS, Scenario, ScenarioError, parse_scenario, resolve_scenario

__all__ = ["MAX_ENTRIES_SCANNED", "MAX_GENERATED_AGENTS", "MAX_REPORT_BYTES", "MAX_SCENARIO_BYTES",
           "FileRefused",
           "ScenarioListing", "load_named_scenario", "nesting_depth", "parse_report",
           "read_bounded", "report_files", "scenario_request", "scenarios", "strip_report"]

MAX_REPORT_BYTES = 16 * 1024 * 1024
"""Largest report file `/api/reports` reads [bytes] (a 256-agent, 10-minute run's report
with its 10 Hz trajectory is about a third of it)."""
MAX_REPORT_DEPTH = 32
"""Deepest nesting of lists and objects a report may have (the coordinator's own: 4)."""
MAX_REPORTS_LISTED = 50
MAX_ENTRIES_SCANNED = 10_000
"""Most entries of a folder one listing looks at, in the order the directory gives them
(the file system's own, the same while the folder is unchanged): a folder of a million
files costs a request what one of this many costs. Of these, the newest reports and the
first scenarios by name are listed."""
MAX_SCENARIO_BYTES = 256 * 1024
MAX_SCENARIO_DEPTH = 16
MAX_SCENARIOS_LISTED = 200
MAX_GENERATED_AGENTS = 256
"""Largest N of ``antipodal:N`` and ``random:N:SEED`` the dashboard starts."""
MAX_SEED = 2**32 - 1
SCENARIO_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,99}\.toml")
_GENERATOR = re.compile(r"(antipodal):(\d{1,6})|(random):(\d{1,6}):(\d{1,12})")


class FileRefused(ValueError):
    """A file the dashboard will not use; the message names the file and why (never its
    contents)."""


def nesting_depth(obj: Any, limit: int) -> int:
    """How deeply lists and dicts nest in ``obj`` (a scalar: 0), counted without recursion
    and only up to ``limit + 1``: whatever is deeper than ``limit`` gives ``limit + 1``."""
    deepest = 0
    stack: list[tuple[Any, int]] = [(obj, 0)]
    while stack:
        o, d = stack.pop()
        if isinstance(o, dict):
            o = list(o.values())
        elif not isinstance(o, list | tuple):
            continue
        d += 1
        deepest = max(deepest, d)
        if d > limit:
            return limit + 1
        stack.extend((v, d) for v in o if isinstance(v, dict | list | tuple))
    return deepest


def read_bounded(path: Path, limit: int) -> bytes:
    """The bytes of the regular file ``path``, at most ``limit`` of them.

    :raises FileRefused: not a regular file, unreadable, or larger than ``limit``.
    """
    try:
        st = path.stat()
        if not stat.S_ISREG(st.st_mode):
            raise FileRefused(f"{path.name}: not a regular file")
        with path.open("rb") as f:  # a buffer of the file's size, not of the limit
            data = f.read(min(st.st_size, limit) + 1)
            if st.st_size < len(data) <= limit:  # it grew since the stat
                data += f.read(limit + 1 - len(data))
    except OSError as exc:
        raise FileRefused(f"{path.name}: cannot read ({exc.strerror or type(exc).__name__})"
                          ) from None
    if len(data) > limit:
        raise FileRefused(f"{path.name}: larger than {limit} bytes")
    return data


def _parse(path: Path, data: bytes, kind: str, depth: int) -> Any:
    """``data`` parsed as JSON or TOML, no deeper than ``depth``."""
    try:
        text = data.decode("utf-8")
        value = json.loads(text) if kind == "json" else tomllib.loads(text)
    except RecursionError:
        raise FileRefused(f"{path.name}: nested too deeply to parse") from None
    except UnicodeDecodeError:
        raise FileRefused(f"{path.name}: not UTF-8 text") from None
    except ValueError as exc:  # json.JSONDecodeError, tomllib.TOMLDecodeError: positions only
        what = "a JSON report" if kind == "json" else "valid TOML"
        raise FileRefused(f"{path.name}: not {what}: {exc}") from None
    if nesting_depth(value, depth) > depth:
        raise FileRefused(f"{path.name}: nested deeper than {depth} levels")
    return value


def parse_report(data: bytes, name: str, limit: int = MAX_REPORT_BYTES) -> dict[str, Any]:
    """A run report from JSON ``data`` (at most ``limit`` bytes, no deeper than
    :data:`MAX_REPORT_DEPTH`); ``name`` names it in errors.

    :raises FileRefused: too large, too deep, not JSON or not an object.
    """
    if len(data) > limit:
        raise FileRefused(f"{name}: larger than {limit} bytes")
    report = _parse(Path(name), data, "json", MAX_REPORT_DEPTH)
    if not isinstance(report, dict):
        raise FileRefused(f"{name}: not a JSON object")
    return report


def strip_report(report: dict[str, Any]) -> dict[str, Any]:
    """A report without its bulky trajectory samples."""
    return {k: v for k, v in report.items() if k != "trajectory_10hz"}


def scan(folder: Path, suffix: str) -> tuple[list[str], bool]:
    """The names ``*<suffix>`` (not hidden ones, as a glob's ``*``) among the first
    :data:`MAX_ENTRIES_SCANNED` entries of ``folder``, and whether it holds more entries
    than that (a folder that cannot be read: none)."""
    found: list[str] = []
    try:
        with os.scandir(folder) as entries:
            for n, entry in enumerate(entries):
                if n == MAX_ENTRIES_SCANNED:
                    return found, True
                if entry.name.endswith(suffix) and not entry.name.startswith("."):
                    found.append(entry.name)
    except OSError:
        pass
    return found, False


def report_files(folder: Path | None) -> tuple[list[dict[str, Any]], bool]:
    """The newest :data:`MAX_REPORTS_LISTED` ``*.json`` reports of ``folder`` (of the entries
    :func:`scan` looks at; by modification time, then name), each as
    ``{"name", "modified", "report"}`` or ``{"name", "error"}``, and whether the folder held
    more entries than :func:`scan` looks at."""
    if folder is None or not folder.is_dir():
        return [], False
    found: list[tuple[float, str]] = []
    names, more = scan(folder, ".json")
    for name in names:
        try:
            found.append(((folder / name).stat().st_mtime, name))
        except OSError:
            continue  # gone since the listing
    out: list[dict[str, Any]] = []
    for mtime, name in heapq.nsmallest(MAX_REPORTS_LISTED, found, key=lambda f: (-f[0], f[1])):
        p = folder / name
        try:
            data = parse_report(read_bounded(p, MAX_REPORT_BYTES), p.name)
        except FileRefused as exc:
            out.append({"name": p.name, "error": str(exc)})
            continue
        out.append({"name": p.name, "modified": mtime, "report": strip_report(data)})
    return out, more


def _scenario_reason(name: str, exc: ScenarioError) -> str:
    """Why a scenario file is refused: the key and the rule, not the value it holds (nor
    the name of a key the schema does not know: that too is the file's own text)."""
    if exc.why.startswith("unknown key"):
        return f"{name}: {exc.why}"
    if exc.field:
        return f"{name}: {exc.field}: {exc.why}"
    return f"{name}: {str(exc).partition(': ')[2] or 'not a valid scenario'}"


def load_named_scenario(folder: Path, name: str) -> Scenario:
    """Scenario file ``name`` (a bare name) of ``folder``, read bounded and checked with its
    [planner] table.

    :raises FileRefused: not such a name, not a file of ``folder``, or not a valid scenario.
    """
    from agent.config import planner_config_for

    if not SCENARIO_NAME.fullmatch(name):
        raise FileRefused(f"scenario file {name!r}: only plain file names (letters, digits, "
                          "'_', '-', '.') ending in .toml are accepted")
    path = folder / name
    if path.is_symlink() or path.resolve().parent != folder.resolve():
        raise FileRefused(f"{name}: not a file of the scenario directory")
    data = _parse(path, read_bounded(path, MAX_SCENARIO_BYTES), "toml", MAX_SCENARIO_DEPTH)
    try:
        sc = parse_scenario(data, name)
        planner_config_for(sc)
    except ScenarioError as exc:
        raise FileRefused(_scenario_reason(name, exc)) from None
    except RecursionError:
        raise FileRefused(f"{name}: nested too deeply") from None
    return sc


@functools.cache
def _preset_rows() -> tuple[dict[str, Any], ...]:
    """The presets as `/api/scenarios` lists them (made once: they are code, not files)."""
    rows = []
    for name, make in PRESETS.items():
        sc = make()
        rows.append({"name": name, "agents": sc.n, "r_min": sc.r_min, "duration": sc.duration})
    return tuple(rows)


def _file_entry(folder: Path, name: str) -> dict[str, Any]:
    """Scenario file ``name`` of ``folder`` as `/api/scenarios` lists it: summarised, or its
    reason."""
    try:
        sc = load_named_scenario(folder, name)
    except FileRefused as exc:
        return {"name": name, "error": str(exc)}
    return {"name": name, "scenario": sc.name, "agents": sc.n, "r_min": sc.r_min,
            "duration": sc.duration}


_Stamp = tuple[int, int, int, int]  # a file's inode, size, mtime and ctime [ns]


class ScenarioListing:
    """The scenario folder's entries for `/api/scenarios`, each kept until its file changes.

    An entry is reused while the file's inode, size, modification and change times
    (``lstat``, so a symlink's own) are what they were when it was read; the entries of files
    no longer listed are dropped, so at most :data:`MAX_SCENARIOS_LISTED` are kept. One
    listing runs at a time: requests that arrive together read a changed file once.
    """

    def __init__(self) -> None:
        self._entries: dict[str, tuple[_Stamp, dict[str, Any]]] = {}
        self._lock = threading.Lock()

    @property
    def kept(self) -> int:
        """How many files' entries are kept."""
        return len(self._entries)

    def files(self, folder: Path) -> list[dict[str, Any]]:
        """The first :data:`MAX_SCENARIOS_LISTED` ``*.toml`` files of ``folder`` by name."""
        return self.listed(folder)[0]

    def listed(self, folder: Path) -> tuple[list[dict[str, Any]], bool]:
        """:meth:`files`, of the entries :func:`scan` looks at, and whether the folder held
        more entries than it looks at."""
        entries, more = scan(folder, ".toml")
        names = heapq.nsmallest(MAX_SCENARIOS_LISTED, entries)
        paths = [folder / name for name in names]
        with self._lock:
            kept: dict[str, tuple[_Stamp, dict[str, Any]]] = {}
            for p in paths:
                try:
                    st = p.lstat()
                except OSError:
                    continue  # gone since the glob: listed below with the reason reading gives
                stamp = (st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)
                old = self._entries.get(str(p))
                kept[str(p)] = old if old is not None and old[0] == stamp else (
                    stamp, _file_entry(folder, p.name))
            self._entries = kept
        return [dict(kept[str(p)][1]) if str(p) in kept else _file_entry(folder, p.name)
                for p in paths], more


def scenarios(folder: Path | None, listing: ScenarioListing | None = None) -> dict[str, Any]:
    """What `/api/scenarios` lists: presets, generators and the scenario folder's files
    (each valid one summarised, each other one with its reason; ``files_truncated``: the
    folder holds more than :data:`MAX_ENTRIES_SCANNED` entries, the files are those of the
    entries looked at); ``listing`` keeps the files' entries between calls (None: every
    file is read)."""
    generators = [
        {"pattern": "antipodal:N", "text": "N agents on a circle fly to the antipodal point",
         "max_n": MAX_GENERATED_AGENTS},
        {"pattern": "random:N:SEED", "text": "random starts and goals at least 0.8 m apart",
         "max_n": MAX_GENERATED_AGENTS},
    ]
    out: list[dict[str, Any]] = []
    more = False
    if folder is not None and folder.is_dir():
        out, more = (listing if listing is not None else ScenarioListing()).listed(folder)
    return {"presets": [dict(r) for r in _preset_rows()], "generators": generators,
            "files": out, "files_truncated": more,
            "dir": str(folder) if folder is not None else None}


def scenario_request(text: str, folder: Path | None) -> str:
    """The ``swarm up`` argument for a scenario request: a preset or a generator as given,
    or the path of a named file of ``folder``.

    :raises FileRefused: anything else, or an invalid scenario (the reason names the rule).
    """
    from agent.config import planner_config_for

    spec = text.strip()
    if spec.endswith(".toml"):
        if folder is None:
            raise FileRefused(f"scenario file {spec!r}: no scenario directory is configured")
        load_named_scenario(folder, spec)
        return str(folder / spec)
    m = _GENERATOR.fullmatch(spec)
    if spec not in PRESETS and m is None:
        raise FileRefused(f"scenario {spec[:64]!r}: use a preset ({', '.join(PRESETS)}), "
                          f"antipodal:N, random:N:SEED (N <= {MAX_GENERATED_AGENTS}) or the "
                          "name of a .toml file in the scenario directory")
    if m is not None:
        n = int(m.group(2) or m.group(4))
        if n > MAX_GENERATED_AGENTS:
            raise FileRefused(f"scenario {spec!r}: N = {n} is over {MAX_GENERATED_AGENTS}")
        if m.group(5) is not None and int(m.group(5)) > MAX_SEED:
            raise FileRefused(f"scenario {spec!r}: SEED is over {MAX_SEED}")
    try:
        planner_config_for(resolve_scenario(spec))
    except ScenarioError as exc:
        raise FileRefused(str(exc)) from None
    return spec

