"""``rig bench-host``: serve the bench API from the fault and instrument board (smbus2).

A thin shell over :func:`rig.bench_host.server.run_bench_host` (docs/bench-host.md).
"""

from __future__ import annotations

import sys

import click

from rig.faultboard import DUTY_ADC_ADDRS, FAULTBOARD_ADDR, MONITOR_ADDR, SENSE_ADDR, FaultBoard


@click.command("bench-host")
@click.option("--i2c", "bus", default="i2c-1", show_default=True,
              help="The bench host's I2C bus with the fault and instrument board (i2c-N or N).")
@click.option("--listen", default="127.0.0.1", show_default=True,
              help="Address to serve the bench API on (0.0.0.0: the lab network; anyone who "
                   "reaches it can press the E-stop and cut the DUT's power).")
@click.option("--port", type=click.IntRange(0, 65535), default=7070, show_default=True,
              help="TCP port of the bench API (0: a free one; the ready line has it).")
@click.option("--no-senses", is_flag=True, help="The board has no sense MCP23017 at 0x21.")
@click.option("--no-monitor", is_flag=True, help="The board has no INA219 at 0x40.")
@click.option("--no-duty", is_flag=True, help="The board has no ADS1115 duty ADCs at 0x48/0x49.")
def bench_host(bus: str, listen: str, port: int, no_senses: bool, no_monitor: bool,
               no_duty: bool) -> None:
    """Serve the bench API (JSON lines) from the fault and instrument board until SIGTERM.

    Prints one JSON ready line ({"bench_host": "HOST:PORT", "ops": [...], ...}); at exit
    every fault output is released and the DUT left powered.
    """
    from rig.bench_host.server import run_bench_host

    board = FaultBoard.open(bus, FAULTBOARD_ADDR,
                            sense_address=None if no_senses else SENSE_ADDR,
                            monitor_address=None if no_monitor else MONITOR_ADDR,
                            duty_addresses=None if no_duty else DUTY_ADC_ADDRS)
    sys.exit(run_bench_host(board, listen, port, {"i2c": bus}))
