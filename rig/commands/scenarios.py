"""``rig scenarios``: generated input sequences run on a target with the reference model as the
oracle (docs/oracle.md); a diverging sequence is shrunk and written out as a pytest file.

A thin shell over :mod:`rig.oracle`: options, the target, the output (**contract** with
``--json``: one object ``{"scenarios", "steps", "divergences": [{"requirement", "scenario",
"test_file"}], "seed"}``). Exit status 0: no divergence; 1: a divergence was found.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click

from rig.errors import UsageError


@click.command("scenarios")
@click.option("--target", "target_spec", default="emu", show_default=True,
              help="emu (this checkout's firmware port on the simulated board) or "
                   "emu-tree:DIR (the firmware port of the project tree at DIR)")
@click.option("--count", type=int, default=100, show_default=True,
              help="scenarios to draw (a divergence stops the run early and is shrunk)")
@click.option("--seed", type=int, default=0, show_default=True,
              help="the draw's seed: the same seed draws the same scenarios")
@click.option("--sdkconfig", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="build the target with this sdkconfig (the shadow keeps the defaults)")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path),
              default=Path("scenarios"), show_default=True,
              help="folder the shrunk pytest files are written to")
@click.option("--json", "as_json", is_flag=True, help="print one JSON object (the contract)")
def scenarios(target_spec: str, count: int, seed: int, sdkconfig: Path | None, out_dir: Path,
              as_json: bool) -> None:
    """Draw scenarios, run each on the target and on the shadow, report the first divergence."""
    if not 1 <= count <= 100_000:
        raise UsageError(f"--count must be 1..100000, got {count}")
    if sdkconfig is not None and not sdkconfig.is_file():
        raise UsageError(f"--sdkconfig {sdkconfig}: no such file")
    # imported here: hypothesis and the simulation load only when this command runs
    from rig.oracle.generate import run_scenarios, write_test
    from rig.oracle.model import load_config
    from rig.oracle.targets import open_target

    config = load_config()  # the shadow: this checkout's firmware with the Kconfig defaults
    target = open_target(target_spec, sdkconfig)
    try:
        result = run_scenarios(target, config, count, seed)
    finally:
        target.close()
    divergences = []
    for index, found in enumerate(result.found):
        path = write_test(found, seed, config, out_dir, index)
        divergences.append({"requirement": found.divergence.requirement,
                            "requirements": found.divergence.requirements,
                            "scenario": found.scenarios_needed, "test_file": str(path),
                            "steps": len(found.steps), "summary": found.divergence.summary})
    if as_json:
        click.echo(json.dumps({"scenarios": result.scenarios, "steps": result.steps,
                               "divergences": divergences, "seed": seed,
                               "target": target_spec, "seconds": round(result.seconds, 1)}))
    else:
        click.echo(f"{result.scenarios} scenarios ({result.steps} steps) on {target_spec}, "
                   f"seed {seed}, in {result.seconds:.1f} s")
        for found, row in zip(result.found, divergences, strict=True):
            click.echo(found.divergence.side_by_side())
            click.echo(f"found at scenario {row['scenario']}, shrunk to {row['steps']} steps; "
                       f"test written to {row['test_file']}")
        if not result.found:
            click.echo("no divergence from the reference model")
    sys.exit(1 if result.found else 0)
