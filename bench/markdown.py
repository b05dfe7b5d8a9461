"""The bench's report as a Markdown document (docs/benchmarks.md): a header saying when, where
and on which code it ran and which parts ran, then each part's tables."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from bench.tables import Table
from protocol.files import write_atomic

REGENERATE = ("Regenerate it from a source checkout with `make bench` (the full bench, about "
              "30 minutes on 2 cores), or `swarm bench --markdown docs/benchmarks.md` with "
              "other options.")


@dataclass
class Part:
    """One part of the bench: a heading, the sentence that says what it measures, and its
    tables (a string is Markdown already, such as the fault scorecard's table)."""

    heading: str
    intro: str
    blocks: list[Table | str] = field(default_factory=list)

    def markdown(self) -> str:
        out = [f"## {self.heading}", "", self.intro]
        for b in self.blocks:
            out += ["", b.markdown() if isinstance(b, Table) else b]
        return "\n".join(out)


def document(parts: Sequence[Part], facts: dict[str, str], command: str, ran: Sequence[str],
             not_run: Sequence[str], mode: str) -> str:
    """The whole report: the header (``facts``: :func:`bench.provenance.machine` as the
    bench started; what ran and how), then the parts."""
    facts = dict(facts)
    facts["command"] = f"`{command}`"
    facts["parts run"] = ", ".join(ran) or "none"
    if not_run:
        facts["parts not run"] = ", ".join(not_run)
    facts["mode"] = mode
    out = ["# Benchmarks", "", f"Written by `swarm bench`. {REGENERATE}", "",
           *(f"- {k}: {v}" for k, v in facts.items())]
    for p in parts:
        out += ["", p.markdown()]
    return "\n".join(out) + "\n"


def write_markdown(path: str | Path, text: str) -> Path:
    """Write the report atomically (a temporary file and a rename)."""
    return write_atomic(path, text.encode())
