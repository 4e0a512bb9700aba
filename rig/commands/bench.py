"""``rig bench``: the main job, run by the README's first command.

Until the fault-injection suites exist it runs the safety scenario of ``rig sim-demo`` on the
simulated board in real time and fails if any step breaks a SAFE-* rule.
"""

from __future__ import annotations

import click

from rig.commands.sim_demo import DemoFailed, run_sim_demo


@click.command("bench")
@click.option("--clock", type=click.Choice(["real", "stepped"]), default="real", show_default=True,
              help="real: as on the bench; stepped: instant and exact.")
def bench(clock: str) -> None:
    """Run the main job on the loopback emulator and exit non-zero if a rule fails."""
    click.echo("rig bench: safety scenario on the simulated board (suites arrive with issue 6)")
    result = run_sim_demo("real" if clock == "real" else "stepped", echo=click.echo)
    if not result.ok:
        raise DemoFailed("the safety scenario misbehaved: " + "; ".join(result.failures))
    click.echo("PASS   every step behaved as the SAFE-* rules require")
