"""A dashboard folder of many files costs a request a bounded amount: `/api/reports` and
`/api/scenarios` look at the first MAX_ENTRIES_SCANNED entries of each folder (the order
the directory gives), list the newest reports and the first scenarios by name among them,
the same on every request, and say when the folder held more. Real files, the real app."""

from __future__ import annotations

import json
import os
import time
import tracemalloc
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from dashboard.app import create_app
from dashboard.bridge import SwarmStore
from dashboard.folders import (
    MAX_ENTRIES_SCANNED,
    MAX_REPORT_BYTES,
    MAX_REPORTS_LISTED,
    MAX_SCENARIOS_LISTED,
    read_bounded,
    scan,
)
from dashboard.settings import DashboardSettings

N_FILES = 3 * MAX_ENTRIES_SCANNED  # 30,000 files per folder
SCENARIO = 'version = 1\n[[agents]]\nstart = [0, 0, 1]\ngoal = [1, 0, 1]\n'


class Bridge:
    def __init__(self, store: SwarmStore) -> None:
        self.store = store

    def publish(self, key: str, msg: Any) -> None:
        pass

    def next_seq(self, topic: str) -> int:
        return 1


@pytest.fixture(scope="module")
def crowded(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[TestClient, Path]]:
    """The app over a report folder and a scenario folder of N_FILES files each (reports
    of distinct modification times, scenarios that are valid), plus hidden ones."""
    root = tmp_path_factory.mktemp("crowded")
    scen, rep = root / "scen", root / "rep"
    scen.mkdir()
    rep.mkdir()
    t0 = time.time() - N_FILES
    for k in range(N_FILES):
        (scen / f"s{k:06d}.toml").write_text(SCENARIO)
        p = rep / f"r{k:06d}.json"
        p.write_text(json.dumps({"success": True, "k": k}))
        os.utime(p, (t0 + k, t0 + k))
    settings = DashboardSettings(swarm_id="crowd", scenario_dir=scen, report_dir=rep)
    app = create_app(settings, "crowd-token", Bridge(SwarmStore("crowd")))
    with TestClient(app, base_url="http://127.0.0.1:8000") as client:
        yield client, root


def _traced(call: Any) -> tuple[Any, float, float]:
    """``call()``'s value, its peak Python memory [MB] and its time [s]."""
    tracemalloc.start()
    try:
        t = time.perf_counter()
        out = call()
        return out, tracemalloc.get_traced_memory()[1] / 1e6, time.perf_counter() - t
    finally:
        tracemalloc.stop()


def _crowded_listing(client: TestClient, folder: Path, suffix: str, path: str
                     ) -> tuple[list[str], Any, float]:
    """The names a bounded scan of ``folder`` finds (it stops at the bound), and ``path``'s
    answer with its peak memory [MB]."""
    names, more = scan(folder, suffix)
    assert more and len(names) == MAX_ENTRIES_SCANNED
    r, peak_mb, took = _traced(lambda: client.get(path))
    print(f"{path} over {N_FILES} files: peak {peak_mb:.1f} MB, {took:.2f} s")
    return names, r, peak_mb


def test_a_crowded_scenario_folder_lists_the_first_names_of_a_bounded_scan(
        crowded: tuple[TestClient, Path]) -> None:
    client, root = crowded
    names, r, peak_mb = _crowded_listing(client, root / "scen", ".toml", "/api/scenarios")
    body = r.json()
    assert r.status_code == 200 and body["files_truncated"] is True
    listed = [f["name"] for f in body["files"]]
    assert listed == sorted(names)[:MAX_SCENARIOS_LISTED]  # of the entries looked at
    assert all(f["agents"] == 1 for f in body["files"])
    assert peak_mb < 6.0  # the whole folder listed and sorted: 13 MB
    assert [f["name"] for f in client.get("/api/scenarios").json()["files"]] == listed


def test_a_crowded_report_folder_lists_the_newest_of_a_bounded_scan(
        crowded: tuple[TestClient, Path]) -> None:
    client, root = crowded
    names, r, peak_mb = _crowded_listing(client, root / "rep", ".json", "/api/reports")
    files = r.json()["files"]
    assert r.json()["files_truncated"] is True
    newest = sorted(names, key=lambda n: -(root / "rep" / n).stat().st_mtime)
    assert [f["name"] for f in files] == newest[:MAX_REPORTS_LISTED]
    assert [f["report"]["k"] for f in files] == sorted(
        (f["report"]["k"] for f in files), reverse=True)
    assert peak_mb < 6.0  # the whole folder, and a 16 MiB buffer per file read: 30 MB
    assert client.get("/api/reports").json()["files"] == files


def test_a_small_folder_is_listed_whole_without_hidden_files(tmp_path: Path) -> None:
    for name in ("b.toml", "a.toml", ".hidden.toml", "c.txt"):
        (tmp_path / name).write_text(SCENARIO)
    names, more = scan(tmp_path, ".toml")
    assert sorted(names) == ["a.toml", "b.toml"] and not more
    assert scan(tmp_path / "missing", ".toml") == ([], False)


def test_a_small_file_is_read_with_a_buffer_of_its_size(tmp_path: Path) -> None:
    """Reading a 40-byte report allocates about 40 bytes, not the 16 MiB limit."""
    p = tmp_path / "r.json"
    p.write_text(json.dumps({"success": True}))
    data, peak_mb, _ = _traced(lambda: read_bounded(p, MAX_REPORT_BYTES))
    assert data == p.read_bytes() and peak_mb < 1.0, peak_mb
    with p.open("ab") as f:
        f.write(b" " * 100)
    assert len(read_bounded(p, MAX_REPORT_BYTES)) == len(p.read_bytes())
