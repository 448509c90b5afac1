"""A checker's verdict on a fleet run."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass
class Verdict:
    """``details``: what the verdict rests on (JSON-able, written to ``verdicts.json``); ``figure``:
    the series its plot draws (:mod:`tclfleet.fleet.plots`; empty: no plot), never written;
    ``plot``: the plot's file name in the run folder once drawn."""

    name: str
    passed: bool
    summary: str
    details: dict[str, Any] = field(default_factory=dict)
    plot: str | None = None
    figure: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    def as_json(self) -> dict[str, Any]:
        """The verdict as ``verdicts.json`` holds it: everything but the figure's series."""
        return {"name": self.name, "passed": self.passed, "summary": self.summary, "details": self.details,
                "plot": self.plot}
