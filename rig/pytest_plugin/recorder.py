"""Per-test records the report is built from: requirement ids, verdict, measured values and
timeline samples, written as one JSON part per pytest process (xdist workers included).

It knows pytest's outcomes and nothing of targets or rendering.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any


@dataclass
class Measurement:
    name: str
    value: float
    spec: float | None
    unit: str
    tolerance: float | None = None
    req: str | None = None

    @property
    def within(self) -> bool | None:
        if self.spec is None or self.tolerance is None:
            return None
        return abs(self.value - self.spec) <= self.tolerance


@dataclass
class TimelineSample:
    t_ms: float
    state: str
    motor_drive: float


@dataclass
class Timeline:
    title: str
    req: str | None
    samples: list[TimelineSample] = field(default_factory=list)
    marks: list[tuple[float, str]] = field(default_factory=list)


@dataclass
class TestRecord:
    __test__ = False  # not a pytest test class, despite its name

    nodeid: str
    reqs: list[str]
    outcome: str = "passed"
    duration_s: float = 0.0
    longrepr: str = ""
    skip_reason: str = ""
    measurements: list[Measurement] = field(default_factory=list)
    timelines: list[Timeline] = field(default_factory=list)
    logs: dict[str, str] = field(default_factory=dict)  # name -> path under the report folder

    def to_json(self) -> dict[str, Any]:
        body = asdict(self)
        for m, raw in zip(self.measurements, body["measurements"], strict=True):
            raw["within"] = m.within
        return body


@dataclass
class RunPart:
    """What one pytest process saw."""

    worker: str
    target: dict[str, Any] = field(default_factory=dict)
    records: list[TestRecord] = field(default_factory=list)

    def write(self, folder: Path) -> Path:
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"part-{self.worker}-{os.getpid()}.json"
        doc = {
            "worker": self.worker,
            "target": self.target,
            "records": [r.to_json() for r in self.records],
        }
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(doc, indent=1, default=str))
        tmp.replace(path)
        return path


def junit_properties(m: Measurement, index: int) -> list[tuple[str, str]]:
    """The JUnit ``<property>`` pairs of the test's ``index``-th measurement (1-based), so CI
    test views show each figure beside its spec: ``measurement.1.name`` = ``press -> estop``,
    ``measurement.1.value`` = ``50.0`` (full float precision), ... An absent spec or
    tolerance is left out, not written as "None"."""
    key = f"measurement.{index}"
    pairs = [(f"{key}.name", m.name), (f"{key}.value", str(m.value)), (f"{key}.unit", m.unit)]
    if m.spec is not None:
        pairs.append((f"{key}.spec", str(m.spec)))
    if m.tolerance is not None:
        pairs.append((f"{key}.tolerance", str(m.tolerance)))
    if m.req:
        pairs.append((f"{key}.req", m.req))
    if m.within is not None:
        pairs.append((f"{key}.within", "true" if m.within else "false"))
    return pairs
