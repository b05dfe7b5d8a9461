"""Debian's Chromium through Playwright, for the browser tests: one launch for all of them
(never a downloaded browser)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--no-sandbox", "--headless", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
WIDE = {"width": 1500, "height": 1000}  # the viewport of the tests that draw the swarm

needs_chromium = pytest.mark.skipif(
    not CHROMIUM.exists(),
    reason="Debian's chromium (/usr/bin/chromium) is not installed: apt-get install chromium")


@contextmanager
def chromium_page(viewport: dict[str, int] | None = None,
                  errors: list[str] | None = None) -> Iterator[Any]:
    """A page in a headless Chromium, closed on the way out; with ``errors``, the page's
    console errors and uncaught exceptions are appended to it."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS,
                                     headless=True)
        try:
            page = browser.new_page(**({"viewport": viewport} if viewport else {}))
            if errors is not None:
                page.on("console", lambda m: errors.append(f"console: {m.text}")
                        if m.type == "error" else None)
                page.on("pageerror", lambda e: errors.append(f"page error: {e}"))
            yield page
        finally:
            browser.close()
