"""The report's shadow section (``rig bench --shadow``, docs/oracle.md): per test, whether the
target diverged from the reference firmware replaying its inputs, the first divergence with
both timelines side by side and the requirement ids it touches, or why the test was not
shadowed. Read from ``shadow/*.json``, which the pytest plugin writes per worker."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


@dataclass
class ShadowSummary:
    results: list[dict[str, Any]] = field(default_factory=list)

    @property
    def ran(self) -> bool:
        return bool(self.results)

    @property
    def diverged(self) -> list[dict[str, Any]]:
        return [r for r in self.results if r.get("divergence")]

    @property
    def compared(self) -> list[dict[str, Any]]:
        return [r for r in self.results if "divergence" in r]

    @property
    def not_shadowed(self) -> list[dict[str, Any]]:
        return [r for r in self.results if r.get("not_shadowed") or r.get("error")]

    def line(self) -> str:
        """The one line the terminal summary prints."""
        return (f"shadow: {len(self.diverged)} of {len(self.compared)} shadowed tests diverged "
                f"from the reference firmware; {len(self.not_shadowed)} not shadowed")

    def to_json(self) -> dict[str, Any]:
        return {"diverged": len(self.diverged), "compared": len(self.compared),
                "not_shadowed": len(self.not_shadowed), "results": self.results}


def load_shadow(run_dir: Path) -> ShadowSummary:
    results: list[dict[str, Any]] = []
    for path in sorted((run_dir / "shadow").glob("*.json")):
        doc = json.loads(path.read_text())
        if isinstance(doc, list):
            results += [r for r in doc if isinstance(r, dict)]
    results.sort(key=lambda r: str(r.get("nodeid")))
    return ShadowSummary(results)
