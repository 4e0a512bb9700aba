"""The comparator: what the shadow (the reference) and the target showed for the same inputs,
and the first place they disagree, with both timelines side by side and the requirement ids
the disagreement touches.

Tolerances come from the requirement catalogue (rig/pytest_plugin/catalogue.toml): a timing
may differ by the catalogue tolerance of the requirement it belongs to (in ms), and by one
control period where the catalogue gives none; a speed limit on the wire by SAFE-CLAMP's
tolerance (m/s); motor duties by the same figure (the drive duty is linear in wheel speed).
"""

from __future__ import annotations

import difflib
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from firmware_ref.config import FirmwareConfig
from firmware_ref.hal import US_PER_MS
from firmware_ref.safety.state import SafetyReason
from rig.oracle.model import Observation, Step
from rig.pytest_plugin.requirements import BUILT_IN

R = SafetyReason
# which requirement a transition's reason belongs to
REASON_REQUIREMENTS: dict[str, tuple[str, ...]] = {
    R.BOOT.value: ("SAFE-RELAY",),
    R.SELF_TEST_PASSED.value: ("SAFE-RELAY",),
    R.RELAY_SELF_TEST_FAILED.value: ("SAFE-RELAY",),
    R.BUTTON_PRESSED.value: ("SAFE-ESTOP",),
    R.BUTTON_RELEASED.value: ("SAFE-RECOVERY", "SAFE-ESTOP"),
    R.RESET_REQUESTED.value: ("SAFE-RECOVERY",),
    R.CONFIRMED.value: ("SAFE-RECOVERY",),
    R.RECOVERY_TIMEOUT.value: ("SAFE-RECOVERY",),
    R.SOFT_STOP.value: ("SAFE-RECOVERY",),
    R.WATCHDOG.value: ("SAFE-WATCHDOG",),
    R.RELAY_MISMATCH.value: ("SAFE-RELAY",),
    R.RELAY_FAULT_ESCALATED.value: ("SAFE-RELAY",),
    R.RELAY_FAULT_RESTORED.value: ("SAFE-RELAY",),
    R.SERVICE_CLEARED.value: ("SAFE-RELAY",),
    R.NFAULT.value: ("SAFE-NFAULT",),
    R.OVERCURRENT.value: ("SAFE-THERMAL",),
    R.BROWNOUT.value: ("SAFE-THERMAL",),
    R.POWER_MONITOR_FAILED.value: ("SAFE-THERMAL",),
    R.THERMAL_CRITICAL.value: ("SAFE-THERMAL",),
}
DUTY_TOLERANCE = 1e-3
AUTH_RESULTS = frozenset({"NOT_AUTHORITY", "NOT_OPERATOR"})


def timing_tolerance_us(requirement: str, config: FirmwareConfig) -> int:
    """The catalogue's tolerance for ``requirement`` if it is a timing, else one period."""
    req = BUILT_IN.requirements.get(requirement)
    if req is not None and req.unit == "ms" and req.tolerance is not None:
        return round(req.tolerance * US_PER_MS)
    return config.control_period_us


def value_tolerance(requirement: str = "SAFE-CLAMP") -> float:
    req = BUILT_IN.requirements.get(requirement)
    if req is not None and req.unit == "m/s" and req.tolerance is not None:
        return req.tolerance
    return DUTY_TOLERANCE


@dataclass
class Divergence:
    """The first disagreement between the shadow and the target."""

    kind: str  # "transition", "reply" or "motors"
    t_us: int
    requirements: list[str]
    summary: str
    shadow: list[str] = field(default_factory=list)  # the shadow's timeline around t_us
    target: list[str] = field(default_factory=list)

    @property
    def requirement(self) -> str:
        return self.requirements[0] if self.requirements else "UNKNOWN"

    def side_by_side(self, width: int = 60) -> str:
        """Both timelines in two columns, equal rows aligned, differing ones marked ``*``."""
        rows = [f"first divergence ({self.kind}) at {self.t_us / 1000:.1f} ms, "
                f"requirement(s) {', '.join(self.requirements)}: {self.summary}",
                f"{'shadow (reference)':<{width}}  | target"]
        matcher = difflib.SequenceMatcher(a=self.shadow, b=self.target, autojunk=False)
        for tag, i1, i2, j1, j2 in matcher.get_opcodes():
            left, right = self.shadow[i1:i2], self.target[j1:j2]
            for k in range(max(len(left), len(right))):
                a = left[k] if k < len(left) else ""
                b = right[k] if k < len(right) else ""
                mark = " " if tag == "equal" else "*"
                rows.append(f"{a[:width]:<{width}} {mark}| {b[:width]}")
        return "\n".join(rows)

    def to_json(self) -> dict[str, Any]:
        return {"kind": self.kind, "t_us": self.t_us, "requirements": self.requirements,
                "summary": self.summary, "shadow": self.shadow, "target": self.target}


def _fmt_t(t_us: int) -> str:
    return f"{t_us / 1000:10.1f} ms"


def timeline(obs: Observation, steps: list[Step]) -> list[tuple[int, str]]:
    """Inputs, transitions, replies and motor changes of one run, in board-time order."""
    rows: list[tuple[int, int, str]] = []
    for i, (t, step) in enumerate(zip(obs.step_times, steps, strict=False)):
        if step.get("op") != "wait":
            args = " ".join(f"{k}={v}" for k, v in step.items() if k != "op")
            rows.append((t, 0, f"in  #{i} {step['op']} {args}".rstrip()))
    for t, _, to, reason in obs.transitions:
        rows.append((t, 1, f"-> {to.removeprefix('SAFETY_')} ({reason})"))
    for i, t, result, state, limit, holds in obs.replies:
        rows.append((t, 2, f"<- #{i} {result} {state.removeprefix('SAFETY_')} "
                           f"limit={limit:.3f}{' auth' if holds else ''}"))
    for t, duties in obs.motors:
        rows.append((t, 3, "motors " + " ".join(f"{d:+.3f}" for d in duties)))
    rows.sort(key=lambda r: (r[0], r[1]))
    return [(t, text) for t, _, text in rows]


def _window(obs: Observation, steps: list[Step], t_us: int, before: int = 8,
            after: int = 4) -> list[str]:
    rows = timeline(obs, steps)
    cut = next((i for i, (t, _) in enumerate(rows) if t > t_us), len(rows))
    return [f"{_fmt_t(t)}  {text}" for t, text in rows[max(0, cut - before):cut + after]]


def _last_reason(obs: Observation, t_us: int) -> str | None:
    reasons = [r for t, _, _, r in obs.transitions if t <= t_us]
    return reasons[-1] if reasons else None


def _duty_at(obs: Observation, t_us: int) -> tuple[float, float, float, float]:
    current = (0.0, 0.0, 0.0, 0.0)
    for t, duties in obs.motors:
        if t > t_us:
            break
        current = duties
    return current


def _duties_differ(a: tuple[float, ...], b: tuple[float, ...]) -> bool:
    return any(abs(x - y) > DUTY_TOLERANCE for x, y in zip(a, b, strict=True))


def _last_cmd_us(obs: Observation, steps: list[Step], t_us: int) -> int | None:
    times = [t for t, s in zip(obs.step_times, steps, strict=False)
             if s.get("op") == "cmd" and t <= t_us]
    return times[-1] if times else None


def _compare_transitions(shadow: Observation, target: Observation,
                         config: FirmwareConfig) -> tuple[int, list[str], str] | None:
    for i in range(max(len(shadow.transitions), len(target.transitions))):
        a = shadow.transitions[i] if i < len(shadow.transitions) else None
        b = target.transitions[i] if i < len(target.transitions) else None
        reqs: list[str] = []
        # the earlier of the two first (the target's on a tie): the side that acted first
        # names the rule the other one broke by not acting then
        for side in sorted((x for x in (b, a) if x is not None), key=lambda x: x[0]):
            if side is not None:
                reqs += [r for r in REASON_REQUIREMENTS.get(side[3], ()) if r not in reqs]
        if a is None or b is None:
            seen = a if a is not None else b
            assert seen is not None
            who = "shadow" if a is None else "target"
            return seen[0], reqs, (f"the {who} never made transition #{i}: "
                                   f"{seen[1]} -> {seen[2]} ({seen[3]})")
        if a[1:] != b[1:]:
            return (min(a[0], b[0]), reqs,
                    f"transition #{i}: shadow {a[2]} ({a[3]}), target {b[2]} ({b[3]})")
        tol = min(timing_tolerance_us(r, config) for r in reqs) if reqs else \
            config.control_period_us
        if abs(a[0] - b[0]) > tol:
            return (min(a[0], b[0]), reqs,
                    f"transition #{i} to {a[2]} at {a[0] / 1000:.1f} ms on the shadow, "
                    f"{b[0] / 1000:.1f} ms on the target (tolerance {tol / 1000:g} ms)")
    return None


def _compare_replies(shadow: Observation, target: Observation
                     ) -> tuple[int, list[str], str] | None:
    for a, b in zip(shadow.replies, target.replies, strict=False):
        same_limit = abs(a[4] - b[4]) <= value_tolerance()
        if a[2:4] == b[2:4] and a[5] == b[5] and same_limit:
            continue
        if {a[2], b[2]} & AUTH_RESULTS or a[5] != b[5]:
            reqs = ["NET-AUTH"]
        elif {a[2], b[2]} <= {"ACCEPTED", "CLAMPED"} or not same_limit:
            reqs = ["SAFE-CLAMP"]
        else:
            reason = _last_reason(shadow, a[1])
            reqs = list(REASON_REQUIREMENTS.get(reason or "", ())) or ["SAFE-ESTOP"]
            if "SAFETY_ESTOPPED" in (a[3], b[3]) and "SAFE-ESTOP" not in reqs:
                reqs.insert(0, "SAFE-ESTOP")  # nothing may drive while ESTOPPED, whatever the cause
        return (a[1], reqs, f"reply to request #{a[0]}: shadow {a[2]} {a[3]} "
                            f"limit={a[4]:.4f}, target {b[2]} {b[3]} limit={b[4]:.4f}")
    if len(shadow.replies) != len(target.replies):
        return (shadow.end_us, ["NET-UDP"],
                f"{len(shadow.replies)} replies on the shadow, {len(target.replies)} on the target")
    return None


def _compare_motors(shadow: Observation, target: Observation, steps: list[Step],
                    config: FirmwareConfig) -> tuple[int, list[str], str] | None:
    tol = config.control_period_us
    for t in sorted({t for t, _ in shadow.motors} | {t for t, _ in target.motors}):
        a, b = _duty_at(shadow, t), _duty_at(target, t)
        if not _duties_differ(a, b):
            continue
        # a change a little earlier or later on one side is within the timing tolerance
        if not _duties_differ(_duty_at(shadow, t + tol), _duty_at(target, t + tol)):
            continue
        stopped_a, stopped_b = not any(a), not any(b)
        near = [r for side in (shadow, target) for tt, _, _, r in side.transitions
                if abs(tt - t) <= 2 * tol]
        if stopped_a != stopped_b and not near and _last_cmd_us(shadow, steps, t) is not None:
            # one side stopped (or kept driving) with no state change to explain it
            reqs = ["SAFE-CMDVEL-TIMEOUT"]
        elif stopped_a != stopped_b:
            reason = near[0] if near else _last_reason(shadow, t) or ""
            reqs = list(REASON_REQUIREMENTS.get(reason, ())) or ["SAFE-ESTOP"]
        else:
            reqs = ["SAFE-CLAMP", "SAFE-THERMAL"]
        fmt = " ".join
        return (t, reqs, f"motor duties at {t / 1000:.1f} ms: shadow "
                         f"{fmt(f'{d:+.3f}' for d in a)}, target {fmt(f'{d:+.3f}' for d in b)}")
    return None


def compare(shadow: Observation, target: Observation, steps: list[Step],
            config: FirmwareConfig) -> Divergence | None:
    """The earliest disagreement (by board time) between the two runs, or None."""
    found: list[tuple[int, int, str, list[str], str]] = []
    for order, (kind, hit) in enumerate((
            ("transition", _compare_transitions(shadow, target, config)),
            ("reply", _compare_replies(shadow, target)),
            ("motors", _compare_motors(shadow, target, steps, config)))):
        if hit is not None:
            found.append((hit[0], order, kind, hit[1], hit[2]))
    if not found:
        return None
    t_us, _, kind, reqs, summary = min(found, key=lambda f: (f[0], f[1]))
    return Divergence(kind, t_us, reqs, summary, _window(shadow, steps, t_us),
                      _window(target, steps, t_us))


# -- shadow runs of the suites (rig.oracle.recording): motors are sampled, not followed --------
def _compare_samples(shadow: Observation, samples: Sequence[tuple[int, tuple[float, ...]]],
                     steps: list[Step], config: FirmwareConfig, duty_tolerance: float
                     ) -> tuple[int, list[str], str] | None:
    """Each motor reading the target's instruments took against the shadow's drive at that
    board time, one control period either side (a change may fall on either side of a tick)."""
    tol = config.control_period_us
    for t, seen in samples:
        # the drive the shadow had at any moment within one period of the sample
        options = [_duty_at(shadow, t), _duty_at(shadow, t - tol),
                   *(d for tt, d in shadow.motors if t - tol < tt <= t + tol)]
        if any(all(abs(x - y) <= duty_tolerance for x, y in zip(o, seen, strict=False))
               for o in options):
            continue
        a = options[0]
        stopped_a, stopped_b = not any(a), not any(seen)
        near = [r for tt, _, _, r in shadow.transitions if abs(tt - t) <= 2 * tol]
        if stopped_a != stopped_b and not near and _last_cmd_us(shadow, steps, t) is not None:
            reqs = ["SAFE-CMDVEL-TIMEOUT"]
        elif stopped_a != stopped_b:
            reason = near[0] if near else _last_reason(shadow, t) or ""
            reqs = list(REASON_REQUIREMENTS.get(reason, ())) or ["SAFE-ESTOP"]
        else:
            reqs = ["SAFE-CLAMP", "SAFE-THERMAL"]
        fmt = " ".join
        return (t, reqs, f"motor duties at {t / 1000:.1f} ms: shadow "
                         f"{fmt(f'{d:+.3f}' for d in a)}, target's instruments "
                         f"{fmt(f'{d:+.3f}' for d in seen)} (tolerance {duty_tolerance:g})")
    return None


def compare_shadow(shadow: Observation, target: Observation, steps: list[Step],
                   config: FirmwareConfig, samples: Sequence[tuple[int, tuple[float, ...]]],
                   duty_tolerance: float = DUTY_TOLERANCE) -> Divergence | None:
    """:func:`compare` for a suite's test: transitions and replies as there, the motors as
    the instruments' samples (``samples``: board time, duties) against the shadow's drive."""
    found: list[tuple[int, int, str, list[str], str]] = []
    for order, (kind, hit) in enumerate((
            ("transition", _compare_transitions(shadow, target, config)),
            ("reply", _compare_replies(shadow, target)),
            ("motors", _compare_samples(shadow, samples, steps, config, duty_tolerance)))):
        if hit is not None:
            found.append((hit[0], order, kind, hit[1], hit[2]))
    if not found:
        return None
    t_us, _, kind, reqs, summary = min(found, key=lambda f: (f[0], f[1]))
    changes: list[tuple[int, tuple[float, float, float, float]]] = []
    for t, d in samples:  # the timeline shows a reading when it differs from the one before
        if len(d) == 4 and (not changes or changes[-1][1] != tuple(d)):
            changes.append((t, (d[0], d[1], d[2], d[3])))
    shown = Observation(transitions=target.transitions, replies=target.replies,
                        step_times=target.step_times, end_us=target.end_us, motors=changes)
    return Divergence(kind, t_us, reqs, summary, _window(shadow, steps, t_us),
                      _window(shown, steps, t_us))
