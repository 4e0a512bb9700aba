"""``rig emulate``: the loopback emulator, reachable exactly as a board (ready line on stdout).

A thin shell over :func:`rig.emulator.process.run_emulator`; it only turns options into an
:class:`~rig.emulator.board.EmulatorOptions`.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import logging
import sys
from pathlib import Path

import click

from firmware_ref.config import ConfigError, FirmwareConfig
from provisioning.identity import MacAddress
from rig.emulator.board import BoardService, EmulatorError, EmulatorOptions, PortPlan
from rig.errors import UsageError, UserError
from rig.sdkconfig import load_options

PORT = click.IntRange(0, 65535)


@click.command("emulate")
@click.option("--state-dir", required=True, type=click.Path(file_okay=False, path_type=Path),
              help="Board state (flash.bin, board.json): the same directory is the same board.")
@click.option("--mac", help="eFuse MAC AA:BB:CC:DD:EE:FF (default: chosen once, kept in the "
              "state directory).")
@click.option("--clock", type=click.Choice(["real", "stepped"]), default="real",
              show_default=True, help="stepped: time moves only through the bench API's advance.")
@click.option("--host", default="127.0.0.1", show_default=True,
              help="IPv4 address every port binds (and telemetry is sent to); 0.0.0.0 opens "
              "the board to the network.")
@click.option("--port-base", type=PORT, help="0: every port free; N: DTLS N, command N+1, "
              "telemetry N+2, ROM N+3, bench API N+4.")
@click.option("--dtls-port", type=PORT, help="DTLS port (default: CONFIG_ROBOT_DTLS_PORT).")
@click.option("--command-port", type=PORT, help="Plaintext command port (default 8888).")
@click.option("--telemetry-port", type=PORT,
              help="UDP port on 127.0.0.1 the board sends telemetry to (default 9999).")
@click.option("--rom-port", type=PORT, help="ROM loader TCP port (default: free).")
@click.option("--control-port", type=PORT, help="Bench API TCP port (default: free).")
@click.option("--rom-idle-timeout", type=click.FloatRange(0.1, 3600), default=30.0,
              show_default=True, help="Seconds a silent ROM-port client holds the board in "
              "download mode before it is dropped and the firmware boots.")
@click.option("--flash-encryption", is_flag=True,
              help="The bootloader enables flash encryption at the first boot (an XTS key "
                   "burned read-protected in the state directory's eFuses; irreversible for that "
                   "board, as on a chip). Needed by provision-keys --encrypt.")
@click.option("--sdkconfig", type=click.Path(dir_okay=False, path_type=Path),
              help="Firmware options (CONFIG_ROBOT_*=...), checked against firmware_ref/Kconfig.")
@click.option("--app-image", type=click.Path(dir_okay=False, path_type=Path),
              help="Flash this app image (rig image build) at start instead of the one built "
                   "from --sdkconfig; the board runs its options (ports stay the command "
                   "line's).")
@click.option("--baud", type=click.IntRange(1200, 10_000_000),
              help="micro-ROS UART baud rate for pacing (default: CONFIG_ROBOT_UART_BAUD).")
@click.option("--no-pace", is_flag=True, help="Do not pace the UART at the baud rate.")
@click.option("--seed", type=int, default=0, show_default=True, help="Simulation noise seed.")
@click.option("--wifi-aps", type=click.Path(dir_okay=False, path_type=Path),
              help='Simulated access points, JSON {"access_points": [{"ssid", "passphrase", '
              '"rssi_dbm", "auth", "channel"}]} (docs/wifi.md); default none.')
@click.option("--as-board", is_flag=True,
              help="Dress rehearsal of a real bench: no emulator bench API; a bench host with "
                   "exactly a real one's ops (docs/bench-host.md) on a simulated fault and "
                   "instrument board; the ready line adds board_target. Real clock only.")
@click.option("--companion", is_flag=True,
              help="Also run the companion (micro-ROS agent on this UART + rosbridge "
                   "WebSocket, docs/companion.md); the ready line adds rosbridge.")
@click.option("--companion-port", type=PORT,
              help="rosbridge port (default 9090; with --port-base: free for 0, else N+5).")
@click.option("--companion-auth-file", type=click.Path(dir_okay=False, path_type=Path),
              help="Require rosbridge's auth op with the secret in this 0600 file.")
@click.option("-v", "--verbose", is_flag=True, help="Log every safety transition to stderr.")
def emulate(
    state_dir: Path,
    mac: str | None,
    clock: str,
    host: str,
    port_base: int | None,
    dtls_port: int | None,
    command_port: int | None,
    telemetry_port: int | None,
    rom_port: int | None,
    control_port: int | None,
    rom_idle_timeout: float,
    flash_encryption: bool,
    sdkconfig: Path | None,
    app_image: Path | None,
    baud: int | None,
    no_pace: bool,
    seed: int,
    wifi_aps: Path | None,
    as_board: bool,
    companion: bool,
    companion_port: int | None,
    companion_auth_file: Path | None,
    verbose: bool,
) -> None:
    """Run the reference firmware on the simulated board until stopped.

    Prints one JSON ready line on stdout (mac, uart, rom, dtls_port, command_port,
    telemetry_port, control, ...); everything else goes to stderr. Save the line to a file
    and name it with --target emu-attach:FILE in the other commands.

    \b
    To stop it: Ctrl-C in its terminal, or `kill PID` (SIGTERM) when it runs in the
    background (`kill %1`, or `kill $!` right after starting it). Either flushes the flash to
    --state-dir and exits 0; the same --state-dir boots the same board again.
    """
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING,
        stream=sys.stderr,
        format="%(asctime)s %(name)s: %(message)s",
    )
    options = build_options(
        state_dir, mac, clock, port_base,
        {"dtls": dtls_port, "command": command_port, "telemetry": telemetry_port,
         "rom": rom_port, "control": control_port},
        sdkconfig, baud, not no_pace, seed, host,
    )
    options = dataclasses.replace(
        options, rom_idle_timeout_s=rom_idle_timeout, flash_encryption=flash_encryption,
        app_image=None if app_image is None else checked_app_image(app_image),
    )
    try:
        from rig.emulator.process import run_emulator
        from rig.emulator.uros_service import default_services
        from rig.emulator.wifi_service import WifiService

        wifi = WifiService.from_files(wifi_aps, load_options(sdkconfig), seed)
        services: list[BoardService] = [*default_services(), wifi]
        if companion:
            services.append(companion_service(port_base, companion_port, companion_auth_file))
        if as_board:
            from rig.bench_host.rehearsal import run_as_board

            status = run_as_board(options, services=services)
        else:
            status = run_emulator(options, services=services)
    except KeyboardInterrupt:
        # Ctrl-C before the board was up (run_emulator handles it from then on): nothing
        # ran, so nothing is lost; a clean stop, not click's "Aborted!"
        print("interrupted before the emulated board was up; stopped", file=sys.stderr)
        status = 0
    sys.exit(status)


def checked_app_image(path: Path) -> bytes:
    """The image file's bytes, refused with a one-line error if the ROM bootloader would not
    boot it."""
    from rig.commands.image import checked, read_image_file

    checked(path)
    return read_image_file(path)


def companion_service(
    port_base: int | None, port: int | None, auth_file: Path | None
) -> BoardService:
    """The companion beside the board, on the port the options give."""
    from rig.commands.companion import read_auth_secret
    from rig.companion.emulated import CompanionService
    from rig.companion.server import DEFAULT_PORT

    if port is None:
        port = DEFAULT_PORT if port_base is None else (0 if port_base == 0 else port_base + 5)
    return CompanionService(port=port, auth_secret=read_auth_secret(auth_file))


def build_options(
    state_dir: Path,
    mac: str | None,
    clock: str,
    port_base: int | None,
    ports: dict[str, int | None],
    sdkconfig: Path | None,
    baud: int | None,
    pace: bool,
    seed: int,
    host: str = "127.0.0.1",
) -> EmulatorOptions:
    """Options from the command line's values; bad values raise a one-line UserError."""
    try:
        ipaddress.IPv4Address(host)
    except ValueError:
        raise UsageError(f"--host {host!r} is not an IPv4 address (e.g. 127.0.0.1)") from None
    if mac is not None:
        MacAddress.parse(mac)  # ValidationError (a UsageError) names what is wrong
    try:
        config = FirmwareConfig.from_sdkconfig(load_options(sdkconfig))
    except ConfigError as exc:
        raise UserError(f"{sdkconfig}: {exc}") from None
    if port_base is not None:
        plan = PortPlan.from_base(port_base)
    else:
        plan = PortPlan(
            dtls=config.dtls_port,
            command=config.udp_command_port,
            telemetry=config.udp_telemetry_port,
        )
    chosen = {k: v for k, v in ports.items() if v is not None}
    plan = PortPlan(**{**vars(plan), **chosen})
    fixed = [p for p in vars(plan).values() if p]
    if len(fixed) != len(set(fixed)):
        raise UsageError(f"two services given the same port: {vars(plan)}; give distinct ports")
    if clock not in ("real", "stepped"):
        raise EmulatorError(f"--clock must be real or stepped, not {clock!r}")
    return EmulatorOptions(
        state_dir=state_dir,
        mac=mac,
        clock="real" if clock == "real" else "stepped",
        ports=plan,
        host=host,
        config=config,
        baud=baud,
        pace=pace,
        seed=seed,
    )
