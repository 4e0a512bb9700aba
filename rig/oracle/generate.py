"""Generated scenarios: hypothesis draws input sequences, each runs on the target and on the
shadow, a diverging one is shrunk to a minimal sequence and written out as a plain pytest file.

The draws aim at the edges of the rules (docs/oracle.md): velocities at and around the speed
limit and the hard cap (and non-finite ones), waits just under, at and over the 500 ms command
timeout, the 1000 ms watchdog, the 50 ms debounce and the 10 s recovery window, button bounces,
faults at every point of a recovery, power cycles in any state, stalls of the control loop
around the watchdog right after a boot or while driving, authority moving between two
operators.
"""

from __future__ import annotations

import math
import pprint
import re
import textwrap
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hypothesis import HealthCheck, Phase, Verbosity, given, settings
from hypothesis import seed as hypothesis_seed
from hypothesis import strategies as st

from firmware_ref.config import FirmwareConfig
from rig.oracle.compare import Divergence, compare
from rig.oracle.model import OPERATORS, Step, run_reference
from rig.oracle.targets import ScenarioTarget

# board-time edges (ms) of the timing rules, with a step either side
EDGE_WAITS_MS = (1.0, 5.0, 9.0, 10.0, 11.0, 20.0, 29.0, 30.0, 31.0, 39.0, 40.0, 49.0, 50.0,
                 51.0, 60.0, 79.0, 80.0, 81.0, 100.0, 200.0, 399.0, 400.0, 401.0, 499.0, 500.0,
                 501.0, 599.0, 600.0, 601.0, 799.0, 800.0, 801.0, 999.0, 1000.0, 1001.0,
                 1499.0, 1500.0, 1501.0, 3000.0, 8999.0, 9000.0, 9001.0, 9999.0, 10000.0,
                 10001.0, 14999.0, 15000.0, 15001.0, 20000.0)
EDGE_SPEEDS = (0.0, 0.1, -0.1, 0.5, -0.5, 0.99, 1.0, -1.0, 1.01, 1.19, 1.2, 1.21, -1.21, 2.0,
               -3.0, 10.0)
ODD_SPEEDS = (math.inf, -math.inf, math.nan)
EDGE_LIMITS = (0.0, 0.1, 0.5, 0.999, 1.0, 1.001, 1.19, 1.2, 1.2001, 1.21, 2.0, -0.1)
EDGE_CURRENTS = (0.0, 1.0, 2.0, 2.6, 2.7, 2.9, 3.0, 3.2, 3.4, 3.6, 4.0, 4.9, 5.0, 5.1, 8.0)
STALLS_MS = (100.0, 500.0, 799.0, 801.0, 999.0, 1001.0, 1499.0, 1501.0, 3000.0)
# waits after an E-stop release: the recovery window starts when the release is debounced
# (50 ms later), so its edges (9 s, 10 s, 15 s mutations and the spec) are offset by that
RECOVERY_WAITS_MS = (10.0, 100.0, 8999.0, 9001.0, 9049.0, 9051.0, 9100.0, 9500.0, 9999.0,
                     10001.0, 10049.0, 10051.0, 10100.0, 14999.0, 15049.0, 15051.0)

who = st.sampled_from(OPERATORS)
wait_ms = st.one_of(st.sampled_from(EDGE_WAITS_MS),
                    st.floats(0.0, 2000.0, allow_nan=False).map(lambda x: round(x, 1)))
speed = st.one_of(st.sampled_from(EDGE_SPEEDS), st.sampled_from(ODD_SPEEDS),
                  st.floats(-2.0, 2.0, allow_nan=False).map(lambda x: round(x, 3)))


def _one(op: str, **args: Any) -> list[Step]:
    return [{"op": op, **args}]


def _flatten(parts: list[list[Step]]) -> list[Step]:
    return [step for part in parts for step in part]


single = st.one_of(
    st.builds(lambda ms: _one("wait", ms=ms), wait_ms),
    st.builds(lambda w, vx, vy, wz: _one("cmd", who=w, vx=vx, vy=vy, wz=wz),
              who, speed, speed, speed),
    st.builds(lambda w, v: _one("limit", who=w, mps=v), who, st.sampled_from(EDGE_LIMITS)),
    st.builds(lambda op, w: _one(op, who=w),
              st.sampled_from(("reset", "confirm", "soft_stop", "release_auth")), who),
    st.sampled_from((_one("press"), _one("release"), _one("service"), _one("power_cycle"))),
    st.builds(lambda d, c: _one("nfault", driver=d, cycles=c),
              st.integers(0, 1), st.sampled_from((1, 2, 3, 4, 5, 50))),
    st.builds(lambda c, m: _one("relay", channel=c, mode=m),
              st.integers(0, 1), st.sampled_from(("stuck_open", "stuck_closed", "welded"))),
    st.builds(lambda c: _one("relay_clear", channel=c), st.integers(0, 1)),
    st.builds(lambda a: _one("current", amps=a), st.sampled_from(EDGE_CURRENTS)),
    st.builds(lambda ms: _one("stall", ms=ms), st.sampled_from(STALLS_MS)),
)

# a command burst then a silence around the command timeout
burst = st.builds(
    lambda w, vx, n, gap, silence: _flatten(
        [[{"op": "cmd", "who": w, "vx": vx, "vy": 0.0, "wz": 0.0}, {"op": "wait", "ms": gap}]
         for _ in range(n)] + [_one("wait", ms=silence)]),
    who, st.sampled_from((0.3, 0.8, 1.0, 1.5)), st.integers(1, 4),
    st.sampled_from((10.0, 100.0, 250.0, 499.0)), wait_ms)
# button bounces around the debounce, then a held press or a release
bounce = st.builds(
    lambda gaps, hold: _flatten(
        [[{"op": "press"}, {"op": "wait", "ms": g}, {"op": "release"}, {"op": "wait", "ms": 5.0}]
         for g in gaps] + [[{"op": "press"}, {"op": "wait", "ms": hold}]]),
    st.lists(st.sampled_from((5.0, 20.0, 29.0, 31.0, 49.0, 51.0, 79.0, 81.0)), max_size=3),
    st.sampled_from((29.0, 31.0, 49.0, 51.0, 79.0, 81.0, 200.0)))
# an E-stop and the recovery after it, with a fault, a confirm and a power cycle at some point
recovery = st.builds(
    lambda w, after, fault, confirm_at: _flatten([
        _one("press"), _one("wait", ms=100.0), _one("release"), _one("wait", ms=after),
        fault, _one("reset", who=w), _one("wait", ms=confirm_at), _one("confirm", who=w),
        _one("wait", ms=20.0),
        [{"op": "cmd", "who": w, "vx": 0.5, "vy": 0.0, "wz": 0.0}, {"op": "wait", "ms": 20.0}],
    ]),
    who, st.sampled_from(RECOVERY_WAITS_MS),
    st.one_of(st.just([]), single), st.sampled_from((0.0, 10.0, 100.0, 1000.0)))
# relay faults until the latch, with power cycles between them
relay_latch = st.builds(
    lambda ch, mode, n, cycle: _flatten(
        [[{"op": "relay", "channel": ch, "mode": mode}, {"op": "wait", "ms": 100.0},
          {"op": "relay_clear", "channel": ch}]
         + ([{"op": "power_cycle"}] if cycle else [{"op": "reset", "who": "A"}])
         + [{"op": "wait", "ms": 300.0}, {"op": "confirm", "who": "A"}]
         for _ in range(n)] + [_one("power_cycle"), _one("wait", ms=300.0)]),
    st.integers(0, 1), st.sampled_from(("stuck_open", "stuck_closed")), st.integers(1, 5),
    st.booleans())
# the default build's rules (the shadow's, so the draws aim at the spec): thermal thresholds
# and model, control period, authority idle release
_FIRMWARE = FirmwareConfig()
THERMAL_THRESHOLDS_C = (_FIRMWARE.thermal_warning_clear_c, _FIRMWARE.thermal_warning_c,
                        _FIRMWARE.thermal_critical_clear_c, _FIRMWARE.thermal_critical_c)
# probes this far under and over a threshold (a threshold set a few degrees off shows)
THERMAL_OFFSETS_C = (1.0, 3.0)
# heavy loads under the over-current limit; the estimate's peak, under or over the critical
THERMAL_AMPS = (3.4, 4.0, 4.5, 4.9)
THERMAL_PEAKS_C = (_FIRMWARE.thermal_critical_c - 1.0, _FIRMWARE.thermal_critical_c + 1.0,
                   _FIRMWARE.thermal_critical_c + 3.0)
# the longest heat-up a draw may ask for; a slower current is replaced by the heaviest one
THERMAL_MAX_HEAT_MS = 12_000.0


def heat_ms(amps: float, from_c: float, to_c: float, cfg: FirmwareConfig = _FIRMWARE) -> float:
    """Board time the estimate takes from ``from_c`` to ``to_c`` with ``amps`` held (the
    firmware's first-order model, exact for a constant current); inf if never reached."""
    steady = cfg.thermal_ambient_c + cfg.thermal_gain_c_per_a2 * amps * amps
    if to_c >= steady:
        return math.inf
    return 1000.0 * cfg.thermal_tau_s * math.log((steady - from_c) / (steady - to_c))


def _sweep_edges(offsets: tuple[float | None, ...]) -> list[float]:
    return [th + sign * off for th, off in zip(THERMAL_THRESHOLDS_C, offsets, strict=True)
            if off is not None for sign in (-1, 1)]


def _thermal_sweep(amps: float, peak: float, up: tuple[float | None, ...],
                   down: tuple[float | None, ...]) -> list[Step]:
    """Heat with ``amps`` to ``peak``, driving briefly at each ``up`` edge on the way (a
    warning halves the speed), then cool with no load, asking for a recovery and driving at
    each ``down`` edge (the critical's hysteresis refuses a reset above its clear level)."""
    ambient = _FIRMWARE.thermal_ambient_c
    if heat_ms(amps, ambient, peak) > THERMAL_MAX_HEAT_MS:
        amps = max(THERMAL_AMPS)
    # over half the 1.0 m/s default limit: a warning (half speed) clamps it, no warning does not
    drive = {"op": "cmd", "who": "A", "vx": 0.8, "vy": 0.0, "wz": 0.0}
    stop = {"op": "cmd", "who": "A", "vx": 0.0, "vy": 0.0, "wz": 0.0}
    # a stop claims authority for A without driving (motor current would heat the estimate)
    steps: list[Step] = [dict(stop), {"op": "current", "amps": amps}]
    now_c = ambient
    for edge in sorted(e for e in _sweep_edges(up) if e < peak):
        steps += [{"op": "wait", "ms": round(heat_ms(amps, now_c, edge), 1)}, dict(drive),
                  {"op": "wait", "ms": 10.0}, dict(stop)]
        now_c = edge
    steps += [{"op": "wait", "ms": round(heat_ms(amps, now_c, peak), 1)},
              {"op": "current", "amps": 0.0}]
    now_c = peak
    for edge in sorted((e for e in _sweep_edges(down) if e < peak), reverse=True):
        cool = 1000.0 * _FIRMWARE.thermal_tau_s * math.log((now_c - ambient) / (edge - ambient))
        steps += [{"op": "wait", "ms": round(cool, 1)}, {"op": "reset", "who": "A"},
                  {"op": "confirm", "who": "A"}, dict(drive), {"op": "wait", "ms": 30.0},
                  dict(stop)]
        now_c = edge
    return steps


# a heavy load heating the driver estimate past its thresholds, then let to cool, probed
# just under and over each threshold on the way up and down
offsets = st.tuples(*(st.sampled_from((None, *THERMAL_OFFSETS_C)) for _ in THERMAL_THRESHOLDS_C))
thermal = st.builds(_thermal_sweep, st.sampled_from(THERMAL_AMPS),
                    st.sampled_from(THERMAL_PEAKS_C), offsets, offsets)
# authority: one operator drives, the other tries, the holder goes idle or releases
handover = st.builds(
    lambda idle, release: _flatten([
        [{"op": "cmd", "who": "A", "vx": 0.2, "vy": 0.0, "wz": 0.0}],
        [{"op": "cmd", "who": "B", "vx": 0.2, "vy": 0.0, "wz": 0.0}],
        _one("release_auth", who="A") if release else [],
        _one("wait", ms=idle),
        [{"op": "cmd", "who": "B", "vx": 0.2, "vy": 0.0, "wz": 0.0}],
        [{"op": "cmd", "who": "A", "vx": 0.2, "vy": 0.0, "wz": 0.0}],
    ]),
    st.sampled_from((100.0, 19999.0, 20001.0, 29999.0, 30001.0)),
    st.booleans())

# nFAULT pulses around the 3-cycle debounce, each started on a control tick or between two (a
# pulse of N periods from a tick is read low on N-1 cycles, from between two on N), with
# board time to see the trip or its absence and a recovery after each
NFAULT_PULSE_CYCLES = (1, 2, 3, 4, 5)


def _nfault_sweep(drive: bool, driver: int, pulses: list[tuple[int, float]]) -> list[Step]:
    period_ms = _FIRMWARE.control_period_us / 1000
    steps: list[Step] = []
    for cycles, phase in pulses:
        steps += [*([{"op": "cmd", "who": "A", "vx": 0.5, "vy": 0.0, "wz": 0.0}] if drive else []),
                  *([{"op": "wait", "ms": phase}] if phase else []),
                  {"op": "nfault", "driver": driver, "cycles": cycles},
                  {"op": "wait", "ms": (cycles + 3) * period_ms},
                  {"op": "reset", "who": "A"}, {"op": "wait", "ms": 20.0},
                  {"op": "confirm", "who": "A"}]
    return steps


nfault_pulse = st.builds(
    _nfault_sweep, st.booleans(), st.integers(0, 1),
    st.lists(st.tuples(st.sampled_from(NFAULT_PULSE_CYCLES), st.sampled_from((0.0, 5.0))),
             min_size=2, max_size=6, unique=True))
# speed limits under, at and over the hard cap, each followed by a drive above it by the
# same operator
limit_drive = st.builds(
    lambda w, limits, v: _flatten(
        [[{"op": "limit", "who": w, "mps": limit},
          {"op": "cmd", "who": w, "vx": v, "vy": 0.0, "wz": 0.0}, {"op": "wait", "ms": 20.0}]
         for limit in limits]),
    who, st.lists(st.sampled_from(EDGE_LIMITS), min_size=2, max_size=4, unique=True),
    st.sampled_from((1.21, 1.5, 2.0, 10.0)))
# authority held by a silent operator: the other one asks 1 ms before the idle release
# (refused) and 1 ms after it (granted), then the first one asks again
authority_idle = st.builds(
    lambda first: [
        {"op": "cmd", "who": first, "vx": 0.2, "vy": 0.0, "wz": 0.0},
        {"op": "wait", "ms": _FIRMWARE.authority_idle_timeout_us / 1000 - 1.0},
        *({"op": "cmd", "who": other, "vx": 0.2, "vy": 0.0, "wz": 0.0}
          for other in OPERATORS if other != first),
        {"op": "wait", "ms": 2.0},
        *({"op": "cmd", "who": other, "vx": 0.2, "vy": 0.0, "wz": 0.0}
          for other in OPERATORS if other != first),
        {"op": "cmd", "who": first, "vx": 0.2, "vy": 0.0, "wz": 0.0}],
    who)

# a stalled control loop and the watchdog: a stall (which takes no board time of its own)
# followed by a wait past it, while driving or not, right after a boot (before the first
# control cycle has fed the watchdog) or on a running board
stall_watchdog = st.builds(
    lambda boot, drive, stall, after: _flatten([
        _one("power_cycle") if boot else [],
        [{"op": "cmd", "who": "A", "vx": 0.5, "vy": 0.0, "wz": 0.0}] if drive else [],
        _one("stall", ms=stall), _one("wait", ms=stall + after),
    ]),
    st.booleans(), st.booleans(),
    st.sampled_from((500.0, 799.0, 801.0, 999.0, 1001.0, 1499.0, 1501.0, 2000.0)),
    st.sampled_from((1.0, 20.0, 100.0, 600.0)))
# an E-stop released, then nothing (or a reset) until past the recovery window
recovery_wait = st.builds(
    lambda w, after, reset: _flatten([
        _one("press"), _one("wait", ms=60.0), _one("release"), _one("wait", ms=after),
        _one("reset", who=w) if reset else [], _one("confirm", who=w), _one("wait", ms=20.0),
    ]),
    who, st.sampled_from(RECOVERY_WAITS_MS), st.booleans())

# board time one scenario may wait in all (ms): enough for a thermal heat-up or an authority
# idle release, short enough that hundreds of scenarios run in minutes
SCENARIO_BUDGET_MS = 32_000.0
# runs the shrinker may spend on one diverging scenario
MAX_SHRINK_ATTEMPTS = 40


def _within_budget(steps: list[Step]) -> list[Step]:
    """Drop the waits past the budget (hypothesis shrinks the result like any list)."""
    out: list[Step] = []
    spent = 0.0
    for step in steps:
        if step["op"] in ("wait", "stall"):
            if spent + float(step["ms"]) > SCENARIO_BUDGET_MS:
                continue
            spent += float(step["ms"])
        out.append(step)
    return out


# the rule edges, one family of draws each
focused = st.one_of(burst, bounce, recovery, relay_latch, thermal, handover, stall_watchdog,
                    recovery_wait, nfault_pulse, limit_drive, authority_idle)
scenario_parts = st.one_of(single, single, single, focused)
# Most scenarios start where the suites do, on a booted board in SAFETY_NORMAL (the relay
# self-test takes 100 ms); some start at power-on, where a command meets SELF_TEST and a stall
# meets a watchdog not yet fed.
SETTLE = [{"op": "wait", "ms": 200.0}]
settle = st.sampled_from((True, True, True, False)).map(lambda on: list(SETTLE) if on else [])
# Every scenario opens with one rule's edge (first, so that its waits fit the budget), then
# other parts in any order: hypothesis copies parts within a scenario to make the next ones,
# so scenarios of chance parts alone would leave most edges untried in a hundred.
scenarios: st.SearchStrategy[list[Step]] = st.builds(
    lambda head, first, parts: _within_budget(head + first + _flatten(parts)),
    settle, focused, st.lists(scenario_parts, max_size=4))


@dataclass
class Found:
    """A divergence hypothesis found and shrank."""

    divergence: Divergence
    steps: list[Step]
    scenarios_needed: int  # scenarios run until the first diverging one
    test_file: Path | None = None


@dataclass
class RunResult:
    scenarios: int = 0  # scenarios run (generation and shrinking)
    steps: int = 0
    found: list[Found] = field(default_factory=list)
    seconds: float = 0.0


class _Diverged(Exception):
    def __init__(self, divergence: Divergence, steps: list[Step]) -> None:
        super().__init__(divergence.summary)
        self.divergence = divergence
        self.steps = steps


def run_scenarios(target: ScenarioTarget, config: FirmwareConfig, count: int, seed: int,
                  shrink_attempts: int = MAX_SHRINK_ATTEMPTS) -> RunResult:
    """Draw up to ``count`` scenarios (hypothesis, seeded); stop at the first divergence and
    shrink it with at most ``shrink_attempts`` further runs."""
    result = RunResult()
    start = time.monotonic()

    def diverges(steps: list[Step]) -> Divergence | None:
        result.scenarios += 1
        result.steps += len(steps)
        target.submit(steps)  # the target's process runs while the shadow runs here
        shadow = run_reference(steps, config)
        return compare(shadow, target.collect(), steps, config)

    def check(steps: list[Step]) -> None:
        divergence = diverges(steps)
        if divergence is not None:
            raise _Diverged(divergence, steps)

    # hypothesis draws; the shrinking is ours: each attempt is a whole board run, and
    # hypothesis's own shrinker would spend minutes on a busy runner
    test = settings(max_examples=count, database=None, deadline=None,
                    phases=(Phase.generate,), suppress_health_check=list(HealthCheck),
                    report_multiple_bugs=False, verbosity=Verbosity.quiet,
                    print_blob=False)(given(scenarios)(check))
    try:
        hypothesis_seed(seed)(test)()
    except _Diverged as exc:
        needed = result.scenarios
        steps, divergence = shrink(exc.steps, exc.divergence, diverges, shrink_attempts)
        result.found.append(Found(divergence, steps, needed))
    result.seconds = time.monotonic() - start
    return result


def _shorter_waits(steps: list[Step]) -> list[list[Step]]:
    """Candidates with one long wait cut to the rule edge below it (or halved)."""
    out = []
    for i, step in enumerate(steps):
        if step["op"] == "wait" and float(step["ms"]) > 1.0:
            ms = float(step["ms"])
            below = [e for e in EDGE_WAITS_MS if e < ms]
            shorter = max(below) if below and max(below) > ms / 2 else round(ms / 2, 1)
            out.append([*steps[:i], {"op": "wait", "ms": shorter}, *steps[i + 1:]])
    return out


def obs_times(steps: list[Step]) -> list[float]:
    """Board time (ms) at which each step starts, from the waits and stalls before it
    (requests, button and faults take no board time)."""
    times, now = [], 0.0
    for step in steps:
        times.append(now)
        if step["op"] == "wait":
            now += float(step["ms"])
    return times


def _cut_after(steps: list[Step], divergence: Divergence, times: list[float]) -> list[Step]:
    t_ms = divergence.t_us / 1000
    margin_ms = 50.0  # a little past it, so a transition within the tolerance still shows
    out: list[Step] = []
    for step, start in zip(steps, times, strict=True):
        if start > t_ms + margin_ms:
            break
        if step["op"] == "wait" and start + float(step["ms"]) > t_ms + margin_ms:
            out.append({"op": "wait", "ms": round(t_ms + margin_ms - start, 1)})
            break
        out.append(step)
    return out


def shrink(steps: list[Step], divergence: Divergence,
           diverges: Callable[[list[Step]], Divergence | None],
           attempts: int) -> tuple[list[Step], Divergence]:
    """Greedy delta debugging: drop chunks (halves, quarters, ... single steps), then shorten
    waits, keeping any candidate that still diverges on the same requirement; at most
    ``attempts`` runs."""
    budget = [attempts]
    wanted = divergence.requirement

    def still(candidate: list[Step]) -> Divergence | None:
        if budget[0] <= 0 or not candidate:
            return None
        budget[0] -= 1
        found = diverges(candidate)
        return found if found is not None and found.requirement == wanted else None

    # nothing after the divergence can have caused it: cut the scenario there first
    cut = _cut_after(steps, divergence, obs_times(steps))
    if cut != steps:
        found = still(cut)
        if found is not None:
            steps, divergence = cut, found
    chunk = max(1, len(steps) // 2)
    while chunk >= 1 and budget[0] > 0:
        i = 0
        while i < len(steps) and budget[0] > 0:
            candidate = steps[:i] + steps[i + chunk:]
            found = still(candidate)
            if found is not None:
                steps, divergence = candidate, found
            else:
                i += chunk
        chunk //= 2
    progress = True
    while progress and budget[0] > 0:
        progress = False
        for candidate in _shorter_waits(steps):
            found = still(candidate)
            if found is not None:
                steps, divergence, progress = candidate, found, True
                break
    return steps, divergence


# -- the pytest file a user can add to suites/ ---------------------------------------------------
def _literal(value: Any) -> str:
    if isinstance(value, float):
        if math.isnan(value):
            return 'float("nan")'
        if math.isinf(value):
            return 'float("inf")' if value > 0 else 'float("-inf")'
        return repr(value)
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k!r}: {_literal(v)}" for k, v in value.items()) + "}"
    if isinstance(value, list):
        return "[" + ", ".join(_literal(v) for v in value) + "]"
    return repr(value)


def test_source(found: Found, seed: int, config: FirmwareConfig, name: str) -> str:
    """A plain pytest test: the shrunk steps, the reference's expected observation, and a run
    on this project's firmware port that must show the same (compared with the oracle's
    tolerances)."""
    expected = run_reference(found.steps, config).to_json()
    d = found.divergence
    steps_src = "[\n" + "".join(f"    {_literal(s)},\n" for s in found.steps) + "]"
    head, *rest = d.side_by_side(44).splitlines()
    side = "\n".join([*(f"# {line}" for line in textwrap.wrap(head, 96)),
                      *(f"# {line}"[:99].rstrip() for line in rest)])
    reqs = ", ".join(repr(r) for r in d.requirements)
    return f'''"""Generated by `rig scenarios --seed {seed}`: a minimal input sequence on which a
target diverged from the reference model ({", ".join(d.requirements)}).

It replays the steps on this project's firmware port (simulated board, stepped clock) and
compares with what the reference showed when the test was written.
"""

# What the run that wrote this test showed:
{side}

import pytest

from rig.oracle.compare import compare
from rig.oracle.model import Observation, Step, load_config, run_reference

STEPS: list[Step] = {steps_src}

EXPECTED = Observation.from_json(
{pprint.pformat(expected, indent=4, width=96, compact=True)}
)


@pytest.mark.req({reqs})
def test_{name}() -> None:
    config = load_config()
    divergence = compare(EXPECTED, run_reference(STEPS, config), STEPS, config)
    assert divergence is None, divergence.side_by_side()
'''


def write_test(found: Found, seed: int, config: FirmwareConfig, folder: Path, index: int) -> Path:
    slug = re.sub(r"[^a-z0-9]+", "_", found.divergence.requirement.lower()).strip("_")
    name = f"scenario_{slug}_seed{seed}_{index}"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"test_{name}.py"
    path.write_text(test_source(found, seed, config, name))
    found.test_file = path
    return path
