"""The emulator-side runner ``rig scenarios`` drives: the firmware port of *one project tree*
on the simulated board, in its own process, one fresh board per scenario.

Started as ``python -m rig.oracle.worker [--sdkconfig FILE]`` with that tree first on
``PYTHONPATH`` (so a copy of the project, such as the mutation check's broken ones, is the
firmware under test while the shadow stays the checkout's). It reads one JSON object a line,
``{"steps": [...]}``, and answers one line each: ``{"observation": {...}}`` or
``{"error": "..."}``; an empty line or end of input ends it. ``{"shadow": CASE}`` (a suite
test's inputs and outputs, rig.oracle.recording) is answered with the first divergence of
the target from the reference, or none.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from firmware_ref.config import FirmwareConfig
from rig.oracle.compare import compare_shadow
from rig.oracle.model import Observation, StepError, load_config, run_reference


def shadow_answer(case: dict[str, Any], config: FirmwareConfig) -> dict[str, Any]:
    """A suite test's recorded case (rig.oracle.recording.ShadowCase) replayed on the
    reference and compared: ``{"nodeid", "divergence": {...} | None}``, or ``"error"``."""
    nodeid = str(case.get("nodeid", "?"))
    try:
        steps = case["steps"]
        shadow = run_reference(steps, config)
        target = Observation.from_json(case["target"])
        samples = [(int(t), tuple(float(x) for x in d)) for t, d in case["samples"]]
        divergence = compare_shadow(shadow, target, steps, config, samples,
                                    float(case.get("duty_tolerance", 1e-3)))
    except (ValueError, KeyError, TypeError) as exc:
        return {"nodeid": nodeid, "error": f"{type(exc).__name__}: {exc}"}
    body = None
    if divergence is not None:
        body = {**divergence.to_json(), "side_by_side": divergence.side_by_side()}
    return {"nodeid": nodeid, "divergence": body, "steps": len(steps),
            "board_ms": round(shadow.end_us / 1000, 1)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--sdkconfig", default=None)
    args = parser.parse_args(argv)
    config = load_config(args.sdkconfig)
    for line in sys.stdin:
        if not line.strip():
            break
        try:
            request = json.loads(line)
            if "shadow" in request:
                answer: dict[str, Any] = shadow_answer(request["shadow"], config)
                sys.stdout.write(json.dumps(answer) + "\n")
                sys.stdout.flush()
                continue
            steps = request["steps"]
            if not isinstance(steps, list):
                raise StepError('"steps" must be a list')
            answer = {"observation": run_reference(steps, config).to_json()}
        except (ValueError, KeyError, TypeError) as exc:
            answer = {"error": f"{type(exc).__name__}: {exc}"}
        sys.stdout.write(json.dumps(answer) + "\n")
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
