"""Shadow runs of the suites (`rig bench --shadow`, rig/oracle/recording.py): inputs the
shadow cannot reproduce mark a test "not shadowed", the sampled motor comparison, and a
suite test on a healthy emulator (no divergence) and on one built from a mutation check's
broken copy (a divergence in the HTML report)."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from rig.links import control_codec as cp
from rig.oracle.compare import compare_shadow
from rig.oracle.model import load_config, run_reference
from rig.oracle.recording import ShadowRecorder

ROOT = Path(__file__).resolve().parents[1]
CONFIG = load_config()


class _NoTarget:
    kind = "emu"
    capabilities = frozenset[str]()


def _reason(rec: ShadowRecorder) -> str | None:
    return rec.not_shadowed  # read afresh: a call above may have set it


def test_inputs_the_shadow_cannot_reproduce_mark_the_test_not_shadowed() -> None:
    rec = ShadowRecorder(_NoTarget(), "t")
    rec.start(lambda *a: None)
    assert rec.not_shadowed is not None and "stepped_clock" in rec.not_shadowed
    rec = ShadowRecorder(_NoTarget(), "t")
    assert rec._request_step("op-alice", "operator", cp.Velocity(1, 0.5, 0.0, 0.0)) == {
        "op": "cmd", "who": "A", "vx": 0.5, "vy": 0.0, "wz": 0.0}
    assert rec._request_step("op-bob", "operator", cp.SoftStop(2)) == {"op": "soft_stop",
                                                                       "who": "B"}
    assert rec._request_step("op-alice", "operator", cp.Ping(3)) is None  # not an input
    assert rec.not_shadowed is None
    assert rec._fault_step({"kind": "relay", "channel": "K2", "mode": "welded"}) == {
        "op": "relay", "channel": 1, "mode": "welded"}
    assert rec._clear_step({"kind": "nfault"}) is None  # never injected: healing is a no-op
    assert rec.not_shadowed is None
    assert rec._fault_step({"kind": "jam", "motor": 0}) is None
    assert _reason(rec) == "fault jam ['kind', 'motor'] has no shadow step"
    robot = ShadowRecorder(_NoTarget(), "t")
    robot._request_step("robot", "robot", cp.Velocity(1, 0.5, 0.0, 0.0))
    assert robot.not_shadowed is not None and "robot identity" in robot.not_shadowed


def test_sampled_motors_match_within_one_period_and_a_drive_the_shadow_never_had_diverges(
) -> None:
    steps = [{"op": "wait", "ms": 200.0},
             {"op": "cmd", "who": "A", "vx": 0.4, "vy": 0.0, "wz": 0.0},
             {"op": "wait", "ms": 600.0}]
    shadow = run_reference(steps, CONFIG)
    target = run_reference(steps, CONFIG)
    driving = next(d for t, d in shadow.motors if any(d))
    # the timeout stops the motors at 700 ms: a sample a control period late still matches
    late = [(200_000, driving), (705_000, driving), (800_000, (0.0, 0.0, 0.0, 0.0))]
    assert compare_shadow(shadow, target, steps, CONFIG, late) is None
    kept = [(200_000, driving), (790_000, driving)]
    divergence = compare_shadow(shadow, target, steps, CONFIG, kept)
    assert divergence is not None and divergence.kind == "motors"
    assert divergence.requirements == ["SAFE-CMDVEL-TIMEOUT"]
    assert "target's instruments" in divergence.summary


def _mutation_check() -> Any:
    spec = importlib.util.spec_from_file_location("mutation_check",
                                                  ROOT / "scripts" / "mutation_check.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["mutation_check"] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def mutant_tree(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    mc = _mutation_check()
    (mutation,) = [m for m in mc.MUTATIONS if m.name == "debounce 80 ms"]
    slot = mc.Slot(tmp_path_factory.mktemp("shadow") / "slot")
    slot.apply(mutation)
    yield slot.folder


def _shadow_bench(tree: Path, work: Path, keyword: str) -> tuple[dict[str, Any], str]:
    """A suite test with --rig-shadow, its target an emulator of ``tree``'s firmware (an
    attached one, so the suites and the shadow stay this checkout's)."""
    from rig.pytest_plugin import provision_emulator
    from rig.target import SpawnedEmulator

    work.mkdir(parents=True, exist_ok=True)
    env_before, cwd_before = os.environ.get("PYTHONPATH"), Path.cwd()
    # the emulator process (`python -m rig emulate`) imports the tree's firmware: the tree is
    # its working directory and its path
    os.environ["PYTHONPATH"] = str(tree)
    os.chdir(tree)
    try:
        emu = SpawnedEmulator.start(work / "board", extra_args=["--no-pace"],
                                    stderr=subprocess.DEVNULL)
    finally:
        os.chdir(cwd_before)
        if env_before is None:
            del os.environ["PYTHONPATH"]
        else:
            os.environ["PYTHONPATH"] = env_before
    try:
        provision_emulator(emu, work / "credentials.json")
        ready = work / "ready.json"
        ready.write_text(emu.info.to_json() + "\n")
        reports = work / "report"
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        env.pop("PYTEST_ADDOPTS", None)
        proc = subprocess.run(
            [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "no:xdist",
             "-p", "no:labgrid", str(ROOT / "suites" / "test_estop_recovery.py"), "-k",
             keyword, f"--rig-target=emu-attach:{ready}",
             f"--rig-credentials={work / 'credentials.json'}", "--rig-shadow",
             f"--rig-report-dir={reports}"],
            cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    finally:
        emu.close()
    summary = json.loads((reports / "summary.json").read_text())
    assert "shadow" in summary, proc.stdout[-2000:]
    return summary["shadow"], (reports / "report.html").read_text()


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_bench_shadow_no_divergence_on_a_healthy_emulator_one_on_a_mutant(
        mutant_tree: Path, tmp_path: Path) -> None:
    keyword = "button_press_estops_after_the_debounce"
    healthy, html = _shadow_bench(ROOT, tmp_path / "healthy", keyword)
    assert healthy["compared"] == 1 and healthy["diverged"] == 0, healthy
    assert "No shadowed test diverged" in html
    broken, html = _shadow_bench(mutant_tree, tmp_path / "mutant", keyword)
    assert broken["compared"] == 1 and broken["diverged"] == 1, broken
    divergence = broken["results"][0]["divergence"]
    assert divergence["requirements"][0] == "SAFE-ESTOP"
    assert divergence["kind"] == "transition"
    assert "Shadow run: divergences from the reference firmware" in html
    assert "ESTOPPED (E-stop button pressed)" in html and "SAFE-ESTOP" in html


@pytest.fixture(scope="module")
def stepped_emulator() -> Iterator[Any]:
    from rig.target import SpawnedEmulator

    emu = SpawnedEmulator.start(clock="stepped", extra_args=["--no-pace"],
                                stderr=subprocess.DEVNULL)
    try:
        yield emu
    finally:
        emu.close()


def _follow_a_press(emu: Any, config: Any) -> tuple[str, Any]:
    """A live shadow (rig console --shadow) attached after a power cycle, then an E-stop
    press and 300 ms: its line, and the shadow."""
    from rig.oracle.live import LiveShadow

    emu.actions.power_cycle()
    emu.wait(300)
    live = LiveShadow(emu, config)
    undo: list[tuple[Any, str, Any]] = []

    def patch(obj: Any, name: str, value: Any) -> None:
        undo.append((obj, name, getattr(obj, name)))
        setattr(obj, name, value)

    live.start(patch)
    seq = 0

    def poll() -> str:
        nonlocal seq
        gt = emu.bench().call("status")
        events = emu.bench().call("events", since=seq)
        seq = int(events["last"])
        return live.poll(int(gt["now_us"]), events["events"])

    try:
        assert poll().startswith("in step")
        emu.actions.estop_press()
        for _ in range(6):
            emu.wait(50)
            line = poll()
        return line, live
    finally:
        emu.actions.estop_release()
        emu.wait(100)  # past the debounce: the next boot sees the button up
        for obj, name, value in reversed(undo):
            setattr(obj, name, value)


def test_the_live_shadow_follows_a_board_and_says_when_one_built_otherwise_diverges(
        stepped_emulator: Any) -> None:
    import dataclasses

    line, live = _follow_a_press(stepped_emulator, CONFIG)
    assert line.startswith("in step") and live._checked >= 3, line  # boot, NORMAL, ESTOPPED
    slower = dataclasses.replace(CONFIG, estop_debounce_us=80_000)
    line, live = _follow_a_press(stepped_emulator, slower)
    assert line.startswith("DIVERGED"), line
    assert live.divergence is not None and live.divergence.requirements[0] == "SAFE-ESTOP"


def test_the_console_links_panel_shows_the_shadow_line_only_with_a_shadow() -> None:
    from rig.console.model import LinkView, View
    from rig.console.widgets.panels import LinksPanel

    panel = LinksPanel(id="links", title="links")
    line = "DIVERGED at 350.0 ms (SAFE-ESTOP): transition #2 ..."
    shown = panel.render_view(View(links=LinkView(shadow=line)))
    assert str(shown).splitlines()[-1] == f"shadow {line}"
    assert any("red" in str(span.style) for span in shown.spans)
    assert "shadow" not in str(panel.render_view(View()))  # no --shadow: the panel is as before


def test_two_different_transitions_name_the_rule_of_the_side_that_acted_first() -> None:
    from rig.oracle.compare import compare
    from rig.oracle.model import Observation

    boot = (0, "SAFETY_ESTOPPED", "SAFETY_SELF_TEST", "boot")
    normal = "relay self-test passed"
    # a slower debounce: the reference E-stops at 50 ms while the target finishes its self-test
    shadow = Observation(transitions=[boot, (50_000, "SAFETY_SELF_TEST", "SAFETY_ESTOPPED",
                                             "E-stop button pressed")])
    target = Observation(transitions=[boot, (100_000, "SAFETY_SELF_TEST", "SAFETY_NORMAL",
                                             normal)])
    late = compare(shadow, target, [{"op": "press"}], CONFIG)
    assert late is not None and late.requirement == "SAFE-ESTOP"
    # a watchdog armed at boot: the target E-stops at 1000 ms, before the reference's NORMAL
    shadow = Observation(transitions=[boot, (1_579_000, "SAFETY_SELF_TEST", "SAFETY_NORMAL",
                                             normal)])
    target = Observation(transitions=[boot, (1_000_000, "SAFETY_SELF_TEST", "SAFETY_ESTOPPED",
                                             "control loop watchdog expired")])
    early = compare(shadow, target, [{"op": "stall", "ms": 1499.0}], CONFIG)
    assert early is not None and early.requirement == "SAFE-WATCHDOG"
