"""Renders ``reports/<run-id>/``: summary.json, report.html (inline SVG plots via matplotlib,
no network needed) from the plugin's ``parts/*.json``.

Knows the record format (rig.pytest_plugin.recorder) and nothing of targets or pytest.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib import resources
from pathlib import Path
from typing import Any

import jinja2

from rig.pytest_plugin.requirements import BUILT_IN, Catalogue, Requirement
from rig.report.shadow import ShadowSummary, load_shadow

VERDICT_ORDER = {"FAIL": 0, "PARTIAL": 1, "PASS": 2, "SKIPPED": 3, "NOT RUN": 4}


@dataclass
class RequirementRow:
    id: str
    rule: str
    verdict: str
    tests: list[dict[str, Any]] = field(default_factory=list)
    measurements: list[dict[str, Any]] = field(default_factory=list)
    section: str = ""
    spec: float | None = None
    tolerance: float | None = None
    unit: str | None = None

    @property
    def skipped(self) -> list[dict[str, str]]:
        """The tests of this requirement that did not run, with pytest's reason for each."""
        return [{"nodeid": t["nodeid"], "reason": t.get("skip_reason") or "no reason given"}
                for t in self.tests if t["outcome"] == "skipped"]

    def to_json(self) -> dict[str, Any]:
        return {"id": self.id, "rule": self.rule, "section": self.section, "spec": self.spec,
                "tolerance": self.tolerance, "unit": self.unit, "verdict": self.verdict,
                "tests": [{"nodeid": t["nodeid"], "outcome": t["outcome"]} for t in self.tests],
                "skipped": self.skipped, "measurements": self.measurements}


@dataclass
class RunSummary:
    run_id: str
    target: dict[str, Any]
    requirements: list[RequirementRow]
    records: list[dict[str, Any]]
    counts: dict[str, int]
    wall_time_s: float | None = None
    require_all: bool = False
    provenance: dict[str, Any] = field(default_factory=dict)
    # one entry per board of a run spread over labgrid places (empty for one target)
    boards: list[dict[str, Any]] = field(default_factory=list)

    @property
    def not_run(self) -> list[str]:
        return [r.id for r in self.requirements if r.verdict == "NOT RUN"]

    @property
    def ok(self) -> bool:
        """No test failed and every requirement a test ran for passed. A requirement no
        test ran (a ``-k`` or one-file run) is NOT RUN and fails the verdict only with
        ``--require-all`` (``rig bench`` passes it)."""
        proven = all(r.verdict == "PASS" or (r.verdict == "NOT RUN" and not self.require_all)
                     for r in self.requirements)
        return proven and not (self.counts.get("failed", 0) or self.counts.get("error", 0))

    def to_json(self) -> dict[str, Any]:
        return {
            "run_id": self.run_id,
            "ok": self.ok,
            "require_all": self.require_all,
            "not_run": self.not_run,
            "provenance": self.provenance,
            "target": self.target,
            "boards": self.boards,
            "counts": self.counts,
            "wall_time_s": self.wall_time_s,
            "requirements": [r.to_json() for r in self.requirements],
            "tests": [
                {"nodeid": r["nodeid"], "reqs": r["reqs"], "outcome": r["outcome"],
                 "skip_reason": r.get("skip_reason", ""),
                 "duration_s": round(r["duration_s"], 4), "measurements": r["measurements"],
                 "logs": r.get("logs", {})}
                for r in self.records
            ],
        }


def load_parts(run_dir: Path) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    target: dict[str, Any] = {}
    records: list[dict[str, Any]] = []
    for part in sorted((run_dir / "parts").glob("part-*.json")):
        doc = json.loads(part.read_text())
        if doc.get("target") and not target:
            target = doc["target"]
        records.extend(doc.get("records", []))
    records.sort(key=lambda r: r["nodeid"])
    return target, records


def load_boards(run_dir: Path) -> list[dict[str, Any]]:
    """Per board (a part's target naming a labgrid ``place``): its target, counts and tests;
    a test whose outcome differs between boards is listed in every board's ``differs``."""
    boards: dict[str, dict[str, Any]] = {}
    for part in sorted((run_dir / "parts").glob("part-*.json")):
        doc = json.loads(part.read_text())
        target = doc.get("target") or {}
        place = target.get("place")
        if not place:
            continue
        board = boards.setdefault(str(place), {"place": str(place), "target": target,
                                               "tests": [], "counts": {}})
        for r in doc.get("records", []):
            board["tests"].append({"nodeid": r["nodeid"], "outcome": r["outcome"]})
            board["counts"][r["outcome"]] = board["counts"].get(r["outcome"], 0) + 1
    outcomes: dict[str, set[str]] = {}
    for board in boards.values():
        board["tests"].sort(key=lambda t: t["nodeid"])
        for t in board["tests"]:
            outcomes.setdefault(t["nodeid"], set()).add(t["outcome"])
    for board in boards.values():
        board["differs"] = [t["nodeid"] for t in board["tests"]
                            if len(outcomes[t["nodeid"]]) > 1]
    return [boards[name] for name in sorted(boards)]


def requirement_verdict(outcomes: set[str]) -> str:
    """FAIL if any test failed; PASS only if every test of the requirement passed; PARTIAL
    when some passed and others were skipped (the rule is not fully proven on this target)."""
    if outcomes & {"failed", "error"}:
        return "FAIL"
    if outcomes == {"passed"}:
        return "PASS"
    if "passed" in outcomes:
        return "PARTIAL"
    return "SKIPPED" if outcomes else "NOT RUN"


def catalogue_of(run_dir: Path) -> Catalogue:
    """The catalogue the run's plugin used (its team files included), or the built-in one for
    parts written without it."""
    path = run_dir / "requirements.json"
    return Catalogue.read(path) if path.exists() else BUILT_IN


def _row(req: Requirement, records: list[dict[str, Any]]) -> RequirementRow:
    tests = [r for r in records if req.id in r["reqs"]]
    verdict = requirement_verdict({t["outcome"] for t in tests})
    meas = [m for t in tests for m in t["measurements"] if m.get("req") in (req.id, None)]
    return RequirementRow(req.id, req.rule, verdict, tests, meas, req.section, req.spec,
                          req.tolerance, req.unit)


def build_summary(run_dir: Path) -> RunSummary:
    target, records = load_parts(run_dir)
    rows = [_row(req, records) for req in catalogue_of(run_dir).requirements.values()]
    counts: dict[str, int] = {}
    for r in records:
        counts[r["outcome"]] = counts.get(r["outcome"], 0) + 1
    # the one wall time: the plugin's controller, from its configure to its sessionfinish
    session: dict[str, Any] = {}
    meta = run_dir / "session.json"
    if meta.exists():
        session = json.loads(meta.read_text())
    if target:
        # the target section says how long the run took on the real clock, how much board
        # time a stepped target went through, and which tests its capabilities ruled out
        target = {**target, "wall_time_s": session.get("wall_time_s"),
                  "skipped_for_capability": skipped_for_capability(records)}
    return RunSummary(run_dir.name, target, rows, records, counts, session.get("wall_time_s"),
                      bool(session.get("require_all")), session.get("provenance") or {},
                      load_boards(run_dir))


_NEEDS = re.compile(r"needs ((?:'[^']+'(?:, )?)+)")


def skipped_for_capability(records: list[dict[str, Any]]) -> dict[str, list[str]]:
    """Node id -> what it skipped for: the capabilities of the plugin's "needs 'x', 'y': ..."
    reason, or what a fixture's "needs ...: why" names."""
    out: dict[str, list[str]] = {}
    for r in records:
        if r.get("outcome") != "skipped":
            continue
        reason = str(r.get("skip_reason") or "")
        match = _NEEDS.search(reason)
        if match:
            out[str(r["nodeid"])] = re.findall(r"'([^']+)'", match.group(1))
        elif "needs " in reason:  # a fixture's own words: "needs an emulator the plugin starts"
            out[str(r["nodeid"])] = [reason.split("needs ", 1)[1].split(":", 1)[0].strip()]
    return out


def spec_window(timeline: dict[str, Any], spec_ms: float | None,
                tolerance_ms: float | None) -> tuple[float, float] | None:
    """Where on the board-time axis the rule's reaction must land: the spec (and tolerance)
    counted from the timeline's first mark (the stimulus), or None without both."""
    marks = timeline.get("marks") or []
    if spec_ms is None or not marks:
        return None
    at = spec_ms + float(marks[0][0])
    tol = tolerance_ms or 0.0
    return at - tol, at + tol


def timeline_svg(timeline: dict[str, Any],
                 window: tuple[float, float] | None = None) -> str:
    """Motor drive and safety state against board time, as an inline SVG; ``window`` shades
    the spec window (spec +- tolerance after the stimulus)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    samples = timeline["samples"]
    t = [s["t_ms"] for s in samples]
    drive = [s["motor_drive"] for s in samples]
    states = sorted({s["state"] for s in samples})
    level = {name: i for i, name in enumerate(states)}
    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(7.5, 3.4),
                                   gridspec_kw={"height_ratios": [3, 2]})
    ax1.step(t, drive, where="post", color="#1f77b4")
    ax1.set_ylabel("max |duty|")
    ax1.set_ylim(-0.05, 1.05)
    ax2.step(t, [level[s["state"]] for s in samples], where="post", color="#d62728")
    ax2.set_yticks(range(len(states)), [s.removeprefix("SAFETY_") for s in states], fontsize=7)
    ax2.set_xlabel("board time (ms)")
    if window is not None:
        for ax in (ax1, ax2):
            ax.axvspan(window[0], window[1], color="#2ca02c", alpha=0.18, linewidth=0)
        ax1.annotate("spec window", (window[1], 0.5), fontsize=7, color="#2ca02c")
    for at, label in timeline.get("marks", []):
        for ax in (ax1, ax2):
            ax.axvline(at, color="#888", linestyle="--", linewidth=0.8)
        ax1.annotate(label, (at, 1.0), fontsize=7, rotation=90, va="top", ha="right")
    ax1.set_title(timeline["title"], fontsize=9)
    fig.tight_layout()
    buf = io.StringIO()
    fig.savefig(buf, format="svg")
    plt.close(fig)
    svg = buf.getvalue()
    return svg[svg.find("<svg"):]


CHANNEL_SUFFIX = ": motors moved"  # suites/test_channels.py's measurement names


def channel_table(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The "who can move the motors" rows: every measurement named ``<channel>: motors
    moved`` (1 = moved, spec = what the robot's table says), one row per channel tried."""
    rows = []
    for rec in records:
        for m in rec["measurements"]:
            name = str(m.get("name", ""))
            if not name.endswith(CHANNEL_SUFFIX):
                continue
            moved = bool(m["value"])
            expected = None if m.get("spec") is None else bool(m["spec"])
            rows.append({"channel": name.removesuffix(CHANNEL_SUFFIX), "moved": moved,
                         "expected": expected, "as_expected": expected in (None, moved),
                         "req": m.get("req"), "nodeid": rec["nodeid"]})
    return rows


def render_html(summary: RunSummary, shadow: ShadowSummary | None = None) -> str:
    env = jinja2.Environment(
        loader=jinja2.FunctionLoader(_template), autoescape=True,
        undefined=jinja2.StrictUndefined,
    )
    rows = {r.id: r for r in summary.requirements}
    plots = []
    for rec in summary.records:
        for n, tl in enumerate(rec["timelines"]):
            if tl["samples"]:
                window = spec_window(tl, *timing_spec(rec, tl, rows))
                plots.append({"nodeid": rec["nodeid"], "req": tl.get("req"),
                              "anchor": f"plot-{anchor(rec['nodeid'])}-{n}",
                              "window": window, "svg": timeline_svg(tl, window)})
    failures = [r for r in summary.records if r["outcome"] in ("failed", "error")]
    return env.get_template("report.html.j2").render(
        s=summary, plots=plots, failures=failures, anchor=anchor,
        channels=channel_table(summary.records),
        plots_of={p["nodeid"]: [q for q in plots if q["nodeid"] == p["nodeid"]] for p in plots},
        generated=datetime.now(UTC).strftime("%Y-%m-%d %H:%M:%S UTC"),
        shadow=shadow or ShadowSummary(),
    )


def timing_spec(record: dict[str, Any], timeline: dict[str, Any],
                rows: dict[str, RequirementRow]) -> tuple[float | None, float | None]:
    """The (spec, tolerance) in ms a timeline's window shows: the test's own first ms
    measurement of the timeline's rule (what the test judged), else the catalogue's spec of
    that rule if it is a timing rule, else none."""
    req = timeline.get("req")
    for m in record.get("measurements", []):
        if m.get("unit") == "ms" and m.get("spec") is not None and m.get("req") in (req, None):
            return float(m["spec"]), m.get("tolerance")
    row = rows.get(req or "")
    if row is not None and row.unit == "ms":
        return row.spec, row.tolerance
    return None, None


def anchor(nodeid: str) -> str:
    """An HTML id for a test: readable letters and digits, plus a short hash of the exact
    test id so ``a.b`` and ``a_b`` never share one."""
    plain = "".join(c if c.isalnum() or c in "-_" else "_" for c in nodeid)
    return f"{plain[-80:]}-{hashlib.sha1(nodeid.encode()).hexdigest()[:8]}"


def _template(name: str) -> str:
    return resources.files("rig.report").joinpath(name).read_text()


def render_run(run_dir: Path) -> RunSummary:
    """Write summary.json and report.html into ``run_dir`` from its parts."""
    summary = build_summary(run_dir)
    shadow = load_shadow(run_dir)
    doc = summary.to_json()
    if shadow.ran:
        doc["shadow"] = shadow.to_json()
    (run_dir / "summary.json").write_text(json.dumps(doc, indent=2))
    (run_dir / "report.html").write_text(render_html(summary, shadow))
    return summary


def update_latest(reports_dir: Path, run_dir: Path) -> Path:
    """Point ``reports/latest`` at ``run_dir`` (relative symlink, replaced atomically)."""
    link = reports_dir / "latest"
    tmp = reports_dir / f".latest-{os.getpid()}"
    if tmp.is_symlink() or tmp.exists():
        tmp.unlink()
    tmp.symlink_to(run_dir.name)
    tmp.replace(link)
    return link
