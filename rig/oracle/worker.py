"""The emulator-side runner ``rig scenarios`` drives: the firmware port of *one project tree*
on the simulated board, in its own process, one fresh board per scenario.

Started as ``python -m rig.oracle.worker [--sdkconfig FILE]`` with that tree first on
``PYTHONPATH`` (so a copy of the project, such as the mutation check's broken ones, is the
firmware under test while the shadow stays the checkout's). It reads one JSON object a line,
``{"steps": [...]}``, and answers one line each: ``{"observation": {...}}`` or
``{"error": "..."}``; an empty line or end of input ends it.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from rig.oracle.model import StepError, load_config, run_reference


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
            steps = request["steps"]
            if not isinstance(steps, list):
                raise StepError('"steps" must be a list')
            answer: dict[str, Any] = {"observation": run_reference(steps, config).to_json()}
        except (ValueError, KeyError, TypeError) as exc:
            answer = {"error": f"{type(exc).__name__}: {exc}"}
        sys.stdout.write(json.dumps(answer) + "\n")
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
