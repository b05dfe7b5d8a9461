"""`make figures`: every figure in docs/img, made from the current code.

- one figure per scenario family, ``paper-4.png``, ``paper-8.png``, ``antipodal-16.png``
  and ``random-16-1.png``: the fast simulator flies the scenario (:func:`sim.plot.plot_result`:
  top and side views, the closest pair joined and circled, the legend outside the axes;
  titled with what it flew and the code version);
- ``dashboard.png``: the dashboard in headless Chromium (Debian's /usr/bin/chromium through
  Playwright) during a real ``swarm up paper-8 --dashboard`` run, captioned below the page
  with the scenario, the moment and how the run ended.

``python -m bench.figures [OUT_DIR] [--only NAME]``, from the checkout (default OUT_DIR:
docs/img). Exit 1 when a run behind a figure did not succeed (the figure is still written,
its title or caption says so).
"""

from __future__ import annotations

import argparse
import io
import json
import queue
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from bench.provenance import code_version
from coordinator.swarm import ROOT, free_port
from protocol.files import write_atomic

SIM_FIGURES = ("paper-4", "paper-8", "antipodal:16", "random:16:1")  # one per family
DASHBOARD_SCENARIO = "paper-8"
DASHBOARD_AT_S = 3.0  # the screenshot: this long into the run
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--headless", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
VIEWPORT = (1500, 1000)  # width, height [px]


def sim_figure(name: str, out_dir: Path, version: str) -> bool:
    """Fly ``name`` in the fast simulator and draw it to OUT_DIR/NAME.png, noting the code
    ``version``; True on success."""
    from protocol.scenario import resolve_scenario
    from sim.fast import simulate
    from sim.plot import plot_result

    result = simulate(resolve_scenario(name))
    path = plot_result(result, name, out_dir / f"{name.replace(':', '-')}.png",
                       note=f"fast simulator, {version}")
    t = result.termination_time_s
    print(f"{path}: {result.arrived}/{result.agents} arrived, "
          f"T = {'-' if t is None else f'{t:.2f}'} s, min distance {result.min_distance_m:.3f} m",
          flush=True)
    return result.success


class _Lines:
    """The output lines of a child process, read on a thread."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.queue: queue.Queue[str] = queue.Queue()
        self.all: list[str] = []
        assert proc.stdout is not None
        self._stdout = proc.stdout
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self._stdout:
            self.all.append(line.rstrip("\n"))
            self.queue.put(self.all[-1])

    def wait_for(self, prefix: str, timeout_s: float) -> str:
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            try:
                line = self.queue.get(timeout=left)
            except queue.Empty:
                break
            if line.strip().startswith(prefix):
                return line
        raise RuntimeError(f"no {prefix!r} line within {timeout_s:.0f} s: "
                           + " | ".join(self.all[-20:]))


def _screenshot(url: str, at_s: float) -> tuple[bytes, dict[str, Any]]:
    """The page at ``url`` once the run has flown ``at_s``, and the run status it showed."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        try:
            page = browser.new_page(viewport={"width": VIEWPORT[0], "height": VIEWPORT[1]})
            page.goto(url, wait_until="load", timeout=20_000)
            page.wait_for_function(
                "(at) => { const s = window.__swarm.snap; return s && s.status && "
                "s.status.phase === 'flying' && s.status.elapsed_s >= at && "
                "Object.keys(window.__swarm.drawn).length === s.agents.length; }",
                arg=at_s, timeout=180_000, polling=50)
            png = page.screenshot()
            status = page.evaluate("JSON.parse(JSON.stringify(window.__swarm.snap.status))")
        finally:
            browser.close()
    return png, status


def _captioned(png: bytes, caption: list[str]) -> bytes:
    """The screenshot with the ``caption`` lines on a strip below it."""
    from matplotlib import font_manager
    from PIL import Image, ImageDraw, ImageFont

    shot = Image.open(io.BytesIO(png)).convert("RGB")
    font = ImageFont.truetype(font_manager.findfont("DejaVu Sans"), 18)
    step = 26
    out = Image.new("RGB", (shot.width, shot.height + 12 + step * len(caption)), "white")
    out.paste(shot, (0, 0))
    draw = ImageDraw.Draw(out)
    draw.line([(0, shot.height), (shot.width, shot.height)], fill="#bbbbbb", width=1)
    for i, text in enumerate(caption):
        draw.text((14, shot.height + 6 + step * i + step // 2), text, fill="#222222",
                  font=font, anchor="lm")
    buf = io.BytesIO()
    out.save(buf, format="PNG", optimize=True)
    return buf.getvalue()


def dashboard_figure(out_dir: Path, version: str, scenario: str = DASHBOARD_SCENARIO,
                     at_s: float = DASHBOARD_AT_S) -> bool:
    """Screenshot the dashboard ``at_s`` into ``swarm up SCENARIO --dashboard``, to
    OUT_DIR/dashboard.png, noting the code ``version``; True when that run succeeded."""
    port = free_port()
    with tempfile.TemporaryDirectory(prefix="figures-dashboard-") as tmp:
        report = Path(tmp) / "report.json"
        argv = ["up", scenario, "--dashboard", "--dashboard-port", str(port),
                "--logs", str(Path(tmp) / "logs"), "--json", str(report)]
        proc = subprocess.Popen([sys.executable, "-m", "coordinator.cli", *argv], cwd=ROOT,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            lines = _Lines(proc)
            lines.wait_for("dashboard listening", 120.0)
            png, status = _screenshot(f"http://127.0.0.1:{port}/", at_s)
            lines.wait_for("the dashboard stays up", 300.0)  # the run is over
            proc.send_signal(signal.SIGINT)  # the launcher then exits with the run's code
            rc = proc.wait(timeout=60.0)
        finally:
            if proc.poll() is None:
                proc.terminate()
                proc.wait(timeout=30.0)
        run = json.loads(report.read_text()) if report.exists() else {}
    ended = (f"The run then succeeded: {run['arrived']}/{run['agents']} arrived in "
             f"{run['termination_time_s']:.1f} s, min distance {run['min_distance_m']:.3f} m"
             if rc == 0 and run.get("success") else f"The run then failed (exit {rc})")
    caption = [f"`swarm {' '.join(argv[:3])}`: the dashboard {status['elapsed_s']:.1f} s into "
               f"the flight, {status['arrived']}/{status['expected']} arrived.",
               f"{ended}. Code: {version}."]
    path = write_atomic(out_dir / "dashboard.png", _captioned(png, caption), fsync=False)
    print(f"{path}: {' '.join(caption)}", flush=True)
    return rc == 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.figures",
                                 description="Make every figure of docs/img from the current "
                                 "code (`make figures`).")
    ap.add_argument("out_dir", nargs="?", default=str(ROOT / "docs" / "img"))
    ap.add_argument("--only", action="append", choices=[*SIM_FIGURES, "dashboard"],
                    help="make only these figures (repeatable)")
    args = ap.parse_args(argv)
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    chosen = args.only or [*SIM_FIGURES, "dashboard"]
    version = code_version()  # before any figure is written (a rewritten one dirties git)
    ok = [sim_figure(n, out, version) for n in SIM_FIGURES if n in chosen]
    if "dashboard" in chosen:
        ok.append(dashboard_figure(out, version))
    return 0 if all(ok) else 1


if __name__ == "__main__":
    sys.exit(main())
