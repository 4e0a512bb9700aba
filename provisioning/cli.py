"""The ``provision-keys`` command line: a thin shell over :mod:`provisioning.flow` and
:mod:`provisioning.inspect`.

It parses options, finds the Wi-Fi password (option, file, environment or hidden prompt),
shows progress and turns every failure into one line; it must not hold provisioning logic.
"""

from __future__ import annotations

import json
import os
import sys
import threading
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import click

from firmware_ref.partitions import DEFAULT_NVS_SIZE
from provisioning import ledger as ledger_mod
from provisioning.encryption import (
    DEFAULT_SCHEME,
    SCHEMES,
    read_hmac_key_file,
    read_keys_file,
)
from provisioning.errors import ProvisioningError, UsageError, UserError, ValidationError, run_cli
from provisioning.flasher import AFTER_MODES, BEFORE_MODES, EsptoolBoard
from provisioning.flow import (
    DTLS_PORT,
    ProvisionRequest,
    ProvisionResult,
    Reporter,
    check_rotate_alone,
    dry_run,
    ledger_entry,
    provision_board,
)
from provisioning.identity import MacAddress, robot_identity
from provisioning.inspect import (
    Source,
    clear_summary,
    decrypted_source,
    inspect_bytes,
    load_file,
    looks_encrypted,
    looks_like_port,
    render_clear,
    render_json,
    render_text,
)
from provisioning.keys import DEFAULT_KEY_BYTES
from provisioning.labgrid import lab_options
from provisioning.paths import HOME_ENV, default_credentials, default_image
from provisioning.resume import InterruptedRunFound
from provisioning.target import lab_ports, parse_target
from provisioning.validate import (
    read_operators_file,
    validate_passphrase,
    validate_speed_limit,
    validate_wifi,
)

PASSWORD_ENV = "PROVISION_KEYS_WIFI_PASSWORD"


class ConsoleReporter:
    """Steps and progress on stderr; a bar on a terminal, a few plain lines otherwise."""

    def __init__(self, quiet: bool = False, verbose: bool = False) -> None:
        self.quiet = quiet
        self.verbose = verbose
        self._tty = sys.stderr.isatty()
        self._last: dict[str, int] = {}

    def step(self, message: str) -> None:
        if not self.quiet:
            click.echo(message, err=True)

    def log(self, message: str) -> None:
        if self.verbose:
            click.echo(message, err=True)

    def progress(self, phase: str, done: int, total: int) -> None:
        if self.quiet or total <= 0:
            return
        pct = min(100, done * 100 // total)
        if self._tty:
            bar = "#" * (pct // 4)
            end = "\n" if done >= total else ""
            line = f"\r{phase:>9} [{bar:<25}] {pct:3d}% {done}/{total} B{end}"
            click.echo(line, err=True, nl=False)
            return
        # Plain logs (CI, pipes): a line per quarter, not one per block.
        quarter = pct // 25
        if self._last.get(phase, -1) < quarter:
            self._last[phase] = quarter
            click.echo(f"{phase}: {pct}% ({done}/{total} bytes)", err=True)


def _read_password_file(path: str) -> str:
    try:
        text = sys.stdin.read() if path == "-" else Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ValidationError(
            f"cannot read --wifi-password-file {path}: {exc.strerror or exc}"
        ) from None
    except UnicodeDecodeError:
        raise ValidationError(f"--wifi-password-file {path} is not UTF-8 text") from None
    # Only the line ending goes: spaces are legal in a passphrase.
    return text.rstrip("\r\n")


def resolve_password(
    ssid: str | None, password: str | None, password_file: str | None, interactive: bool
) -> str | None:
    """One password source: option, file (``-`` = stdin), environment, then a hidden prompt."""
    given = [s for s in (password, password_file) if s is not None]
    if len(given) > 1:
        raise ValidationError(
            "give the Wi-Fi password once: --wifi-password or --wifi-password-file"
        )
    if password is not None:
        return password
    if password_file is not None:
        return _read_password_file(password_file)
    if ssid is None:
        return None  # the environment variable and the prompt serve --wifi-ssid only
    env = os.environ.get(PASSWORD_ENV)
    if env is not None:
        return env
    if interactive:
        value: str = click.prompt(
            f"Wi-Fi password for {ssid!r}",
            hide_input=True,
            confirmation_prompt=True,
            err=True,
        )
        validate_passphrase(value)
        return value
    return None


def _summary(result: ProvisionResult, dry: bool) -> str:
    where = f"nvs {result.partition.offset:#x}+{result.partition.size:#x}"
    if dry:
        head = f"built the NVS image for {result.identity} ({where}) offline; no port touched"
    elif result.rotated:
        head = (
            f"rotated the robot key of {result.identity}: {where} written and verified; "
            f"kept {len(result.kept_keys)} other keys"
        )
    else:
        head = f"provisioned {result.identity} (MAC {result.mac}): {where} written and verified"
    ops = sum(1 for e in result.credentials.identities if e.role == "operator")
    lines = [head, f"identities: robot + {ops} operator(s)"]
    if result.credentials_path is not None:
        lines.append(f"credentials: {result.credentials_path} (mode 0600)")
    else:
        lines.append(
            "credentials: not exported (no --credentials-out); read them back later with "
            "`provision-keys inspect PORT --show-secrets`"
        )
    if result.scheme == "hmac" and not dry and result.keys_path is not None:
        lines.append(f"NVS encrypted (HMAC scheme, eFuse BLOCK_KEY{result.hmac_block}); its "
                     f"HMAC key (for inspect, --rotate): {result.keys_path} (mode 0600)")
    elif result.encrypted and not dry and result.keys_path is not None:
        lines.append(f"NVS encrypted; its keys (for inspect, --rotate): {result.keys_path} "
                     "(mode 0600)")
    return "\n".join(lines)


class SizeType(click.ParamType[int, Any]):
    """A byte count in decimal or 0x-hex (``0x6000``)."""

    name = "SIZE"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> int:
        if isinstance(value, int):
            return value
        try:
            return int(str(value), 0)
        except ValueError:
            self.fail(f"{value!r} is not a size: give bytes, e.g. 0x6000 or 24576", param, ctx)


CONTEXT = {"help_option_names": ["-h", "--help"], "max_content_width": 100}


@click.group(invoke_without_command=True, context_settings=CONTEXT)
@click.option("--port", "-p", metavar="PORT", help="Serial device or pyserial URL (socket://HOST:N).")
@lab_options
@click.option("--target", metavar="emu-attach:FILE|board:uart=..,host=..,rom=PORT|labgrid:PLACE",
              help="The board as the rig commands name it: its ROM port, DTLS port, host and "
                   "MAC come from it (instead of --port, --dtls-port, --host, --mac).")
@click.option("--baud", "-b", type=click.IntRange(9600, 5_000_000), default=None,
              help="Switch to this baud rate after connecting (default: stay at 115200).")
@click.option("--verify", "verify", type=click.Choice(["md5", "readback"]), default="md5",
              show_default=True,
              help="md5: the loader hashes the written partition on the board; readback: also "
                   "read it all back and compare byte for byte (slower, independent of the "
                   "loader's MD5).")
@click.option("--wifi-ssid", metavar="SSID", help="Station SSID (1-32 bytes UTF-8).")
@click.option("--wifi-password", metavar="PASS",
              help="WPA2 passphrase (8-63 printable ASCII) or 64 hex digits. Visible to other "
                   f"users in `ps`: prefer --wifi-password-file, ${PASSWORD_ENV} or the prompt.")
@click.option("--wifi-password-file", metavar="FILE",
              help="Read the Wi-Fi password from FILE ('-' = stdin; one line).")
@click.option("--operator", "operators", multiple=True, metavar="NAME",
              help="Provision operator NAME (identity op-NAME, own key); repeatable.")
@click.option("--operators-file", type=click.Path(dir_okay=False, path_type=Path),
              help="Operator names, one per line ('#' comments).")
@click.option("--speed-limit", type=float, metavar="MPS",
              help="Speed limit in m/s, > 0 and <= 1.2 (stored as mm/s).")
@click.option("--rotate", is_flag=True, help="New robot key; keep every other NVS key as it is.")
@click.option("--resume", is_flag=True,
              help="Finish a run killed after flashing: put its leftover credentials in place.")
@click.option("--key-bytes", type=int, default=DEFAULT_KEY_BYTES, show_default=True,
              help="PSK length in bytes (16..64).")
@click.option("--credentials-out", type=click.Path(dir_okay=False, path_type=Path),
              help="Write the client credentials JSON here (mode 0600; default: "
                   f"IDENTITY.json in ${HOME_ENV} or ~/.local/share/provision-keys, mode 0700).")
@click.option("--force", is_flag=True, help="Overwrite an existing --credentials-out/--image-out.")
@click.option("--host", metavar="HOST", help="Robot address to record in the credentials file.")
@click.option("--dtls-port", type=click.IntRange(1, 65535), default=None,
              help=f"DTLS port to record in the credentials file (default: the target's, "
                   f"else {DTLS_PORT}).")
@click.option("--dry-run", is_flag=True, help="Build the image offline (needs --mac, --image-out).")
@click.option("--mac", metavar="MAC", help="Board MAC for --dry-run (AA:BB:CC:DD:EE:FF).")
@click.option("--image-out", type=click.Path(dir_okay=False, path_type=Path),
              help="Where --dry-run writes the NVS partition image (mode 0600; default: "
                   "IDENTITY-nvs.bin beside the default credentials).")
@click.option("--nvs-size", type=SizeType(), default=DEFAULT_NVS_SIZE,
              show_default=True, help="NVS partition size for --dry-run (e.g. 0x6000).")
@click.option("--no-stub", is_flag=True, help="Talk to the ROM loader only (no flasher stub).")
@click.option("--before", type=click.Choice(BEFORE_MODES), default="no-reset", show_default=True,
              help="esptool reset before connecting (default-reset for auto-reset boards).")
@click.option("--after", type=click.Choice(AFTER_MODES), default="no-reset", show_default=True,
              help="esptool reset after provisioning (hard-reset boots the new settings).")
@click.option("--encrypt", is_flag=True,
              help="Encrypted NVS (flash-encryption scheme): the image from Espressif's "
                   "generator in encrypt mode, its XTS keys in an nvs_keys partition written "
                   "through the chip's flash encryption; a host copy goes to NAME-nvs-keys.bin "
                   "(0600) beside the credentials.")
@click.option("--nvs-keys", type=click.Path(dir_okay=False, path_type=Path),
              help="With --encrypt: the host copy of the board's NVS keys (default: "
                   "NAME-nvs-keys.bin beside the credentials file).")
@click.option("--scheme", type=click.Choice(SCHEMES), default=DEFAULT_SCHEME, show_default=True,
              help="With --encrypt: where the NVS keys come from at boot: flash-enc (an "
                   "nvs_keys partition through flash encryption) or hmac (derived from an "
                   "eFuse HMAC_UP key this run burns with espefuse).")
@click.option("--hmac-key-file", type=click.Path(dir_okay=False, path_type=Path),
              help="With --scheme hmac: the 32-byte HMAC key to burn (or the one the board "
                   "holds); default: a fresh key, kept in NAME-hmac-key.bin (0600).")
@click.option("--hmac-key-block", type=click.IntRange(0, 5), default=None, metavar="N",
              help="With --scheme hmac: burn into eFuse BLOCK_KEYN (what the firmware's "
                   "CONFIG_NVS_SEC_HMAC_EFUSE_KEY_ID names); default the first unused block.")
@click.option("--ledger", type=click.Path(dir_okay=False, path_type=Path),
              help="Append this provisioning to the ledger FILE (JSON lines, hash-chained; key "
                   "fingerprints and the SSID, never a key or the password).")
@click.option("--quiet", "-q", is_flag=True, help="Only the final summary and errors.")
@click.option("--verbose", "-v", is_flag=True, help="Also show esptool's own messages.")
@click.pass_context
def cli(ctx: click.Context, /, **opts: Any) -> None:
    """Provision an ESP32-S3 robot board: DTLS PSKs, Wi-Fi, operators, speed limit.

    Builds the whole NVS image first, flashes it with esptool and verifies it by the
    loader's MD5 (or --verify readback). A failure leaves the board untouched or fully
    provisioned, and says which.
    """
    if ctx.invoked_subcommand is not None:
        if opts["port"] is not None or opts["dry_run"] or opts["target"] is not None:
            raise UsageError(
                f"`{ctx.invoked_subcommand}` takes its own arguments: put them after it"
            )
        return
    run_provision(**opts)


def run_provision(**opts: Any) -> None:
    reporter = ConsoleReporter(quiet=opts["quiet"], verbose=opts["verbose"])
    dry = bool(opts["dry_run"])
    port: str | None = opts["port"]
    mac_text: str | None = opts["mac"]
    image_out: Path | None = opts["image_out"]
    if opts["target"] is not None:
        target = parse_target(opts["target"])
        if port is not None:
            raise UsageError("give the board once: --port or --target")
        if dry:
            mac_text = mac_text or target.mac
        elif target.rom is None:
            raise UsageError(f"--target {opts['target']}: it names no ROM port (add rom=PORT)")
        else:
            port = target.rom
        opts["host"] = opts["host"] or target.host
        opts["dtls_port"] = opts["dtls_port"] or target.dtls_port
    opts["dtls_port"] = opts["dtls_port"] or DTLS_PORT
    if dry:
        if port is not None:
            raise UsageError("--dry-run touches no port: drop --port (or drop --dry-run)")
        if mac_text is None:
            raise UsageError("--dry-run needs --mac MAC (or --target with a MAC)")
        if image_out is None:
            image_out = default_image(robot_identity(MacAddress.parse(mac_text)))
    else:
        if port is None:
            raise UsageError(
                "give --port PORT (a serial device or socket://HOST:N), or --dry-run "
                "--mac MAC --image-out FILE; see --help"
            )
        if mac_text is not None or image_out is not None:
            raise UsageError("--mac and --image-out belong to --dry-run; the board gives its MAC")

    names = list(opts["operators"])
    if opts["operators_file"] is not None:
        names.extend(read_operators_file(opts["operators_file"]))
    # Said before any password prompt, whose answer would be thrown away.
    check_rotate_alone(
        bool(opts["rotate"]),
        bool(names) or opts["wifi_ssid"] is not None or opts["speed_limit"] is not None,
    )
    password = resolve_password(
        opts["wifi_ssid"],
        opts["wifi_password"],
        opts["wifi_password_file"],
        interactive=sys.stdin.isatty(),
    )
    wifi = validate_wifi(opts["wifi_ssid"], password)
    speed = validate_speed_limit(opts["speed_limit"]) if opts["speed_limit"] is not None else None
    request = ProvisionRequest(
        operator_names=tuple(names),
        speed_lim_mm_s=speed,
        wifi_ssid=wifi[0] if wifi else None,
        wifi_password=wifi[1] if wifi else None,
        rotate=bool(opts["rotate"]),
        resume=bool(opts["resume"]),
        key_bytes=int(opts["key_bytes"]),
        credentials_out=opts["credentials_out"],
        force=bool(opts["force"]),
        host=opts["host"],
        dtls_port=opts["dtls_port"],
        encrypt=bool(opts["encrypt"]),
        nvs_keys_file=opts["nvs_keys"],
        scheme=str(opts["scheme"]),
        hmac_key_file=opts["hmac_key_file"],
        hmac_key_block=opts["hmac_key_block"],
        verify=str(opts["verify"]),
    )
    if opts["nvs_keys"] is not None and not opts["encrypt"]:
        raise UsageError("--nvs-keys belongs to --encrypt")
    if dry and request.scheme == "hmac":
        raise UsageError("--scheme hmac burns the board's eFuse key: it needs --port, not "
                         "--dry-run")
    if dry:
        assert mac_text is not None and image_out is not None
        result = dry_run(request, MacAddress.parse(mac_text), image_out, opts["nvs_size"])
        click.echo(_summary(result, dry=True))
        click.echo(f"image: {image_out} (mode 0600; it holds the keys)")
        if result.keys_path is not None:
            click.echo(f"NVS keys: {result.keys_path} (mode 0600; flash them with esptool "
                       "write-flash --encrypt into the nvs_keys partition)")
        _record(opts["ledger"], result, request, offline=True)
        return
    assert port is not None
    request.check()  # refuse bad input before the port is even opened
    reporter.step(f"connecting to {port}")
    board = EsptoolBoard(
        port,
        opts["baud"],
        stub=not opts["no_stub"],
        before=opts["before"],
        after=opts["after"],
        log=reporter.log,
    )
    with board:
        info = board.info
        reporter.step(
            f"connected: {info.chip}, {info.flash_size // (1024 * 1024)} MB flash, "
            f"{'stub' if info.stub else 'ROM loader'}"
        )
        if request.credentials_out is None:
            # the default file is this robot's own: new keys supersede the old ones in it
            path = default_credentials(robot_identity(board.mac))
            request = replace(request, credentials_out=path, force=True)
        try:
            result = provision_board(board, request, reporter)
        except InterruptedRunFound as found:
            result = _finish_interrupted(found, board, request, reporter, port)
    click.echo(_summary(result, dry=False))
    _record(opts["ledger"], result, request, offline=False)


def _record(path: Path | None, result: ProvisionResult, request: ProvisionRequest,
            offline: bool) -> None:
    """One ledger record after the board verified (or the offline image was written)."""
    if path is None:
        return
    try:
        doc = ledger_mod.append(path, ledger_entry(result, request, offline))
    except ledger_mod.LedgerError as exc:
        state = "the image file was written" if offline else "the board is provisioned"
        raise ProvisioningError(f"{exc} ({state}; add its record by hand)") from None
    click.echo(f"ledger: record {doc['seq']} in {path} ({doc['action']})")


def _finish_interrupted(
    found: InterruptedRunFound,
    board: EsptoolBoard,
    request: ProvisionRequest,
    reporter: Reporter,
    port: str,
) -> ProvisionResult:
    """Ask on a terminal; otherwise say, in the one error line, the command that finishes it."""
    target = request.credentials_out or found.leftover.target
    if sys.stdin.isatty() and click.confirm(
        f"{found}. Put it in place as {target} now (the board is not written)?", default=True
    ):
        return provision_board(board, replace(request, resume=True), reporter)
    raise ProvisioningError(
        f"{found}; finish it with: provision-keys --port {port} --credentials-out {target} "
        "--resume (or delete that file to provision the board afresh)"
    )


@cli.command("inspect", context_settings=CONTEXT)
@click.argument("target", metavar="IMAGE_OR_PORT", required=False)
@lab_options
@click.option("--target", "target_spec", metavar="emu-attach:FILE|board:...,rom=PORT|labgrid:PLACE",
              help="Read the board's ROM port named by this target (instead of IMAGE_OR_PORT).")
@click.option("--json", "as_json", is_flag=True,
              help="One JSON object {namespace: {key: {type, value}}}.")
@click.option("--show-secrets", is_flag=True, help="Print PSKs and the Wi-Fi password in clear.")
@click.option("--nvs-keys", type=click.Path(dir_okay=False, path_type=Path),
              help="Decrypt an encrypted NVS with this keys file (NAME-nvs-keys.bin, or the "
                   "generator's keys file).")
@click.option("--hmac-key-file", "--hmac-key", "hmac_key",
              type=click.Path(dir_okay=False, path_type=Path),
              help="Decrypt an encrypted NVS (HMAC scheme) with the 32-byte eFuse HMAC key in "
                   "this file.")
@click.option("--baud", "-b", type=click.IntRange(9600, 5_000_000), default=None,
              help="Baud rate after connecting (a port only).")
@click.option("--no-stub", is_flag=True, help="ROM loader only (a port only).")
@click.option("--before", type=click.Choice(BEFORE_MODES), default="no-reset", show_default=True)
@click.option("--after", type=click.Choice(AFTER_MODES), default="no-reset", show_default=True,
              help="esptool reset when the read is done (hard-reset boots the firmware again).")
def inspect_cmd(
    target: str | None, target_spec: str | None, as_json: bool, show_secrets: bool,
    nvs_keys: Path | None, hmac_key: Path | None, baud: int | None, no_stub: bool, before: str,
    after: str,
) -> None:
    """Dump every namespace and key of an NVS image, a flash dump or a board.

    Secrets (PSKs, the Wi-Fi password) are redacted unless --show-secrets. Reading a board's
    ROM port stops its firmware: a real board stays in the ROM loader until it is reset;
    the emulator boots again by itself when the read is done.
    """
    emulator: bool | None = None  # unknown for a bare port
    if target_spec is not None:
        if target is not None:
            raise UsageError("give the board once: IMAGE_OR_PORT or --target")
        chosen = parse_target(target_spec)
        if chosen.rom is None:
            raise UsageError(f"--target {target_spec}: it names no ROM port (add rom=PORT)")
        target, emulator = chosen.rom, chosen.emulator
    if target is None:
        raise UsageError("give an NVS image, a flash dump, a port or --target")
    path = Path(target)
    if path.is_file():
        source = load_file(path)
    elif looks_like_port(target):
        click.echo(_reset_note(target, emulator, before, after), err=True)
        source = _read_board(target, baud, not no_stub, before, after)
    else:
        raise ProvisioningError(
            f"{target} is neither a file nor a port: give an NVS image, a flash dump or a "
            "serial port / socket:// URL"
        )
    if nvs_keys is not None and hmac_key is not None:
        raise UsageError("give the key material once: --nvs-keys or --hmac-key-file")
    keys = (read_keys_file(nvs_keys) if nvs_keys is not None
            else read_hmac_key_file(hmac_key) if hmac_key is not None else None)
    if keys is not None:
        source = decrypted_source(source, keys)
    elif source.encrypted or looks_encrypted(source.partition_image):
        summary = clear_summary(source.partition_image)
        if as_json:
            click.echo(json.dumps(summary, indent=2))
        else:
            click.echo(render_clear(summary, source.description))
        return
    layout = inspect_bytes(source)
    if as_json:
        click.echo(render_json(layout, show_secrets))
    else:
        click.echo(render_text(layout, source.description, show_secrets))


def _reset_note(port: str, emulator: bool | None, before: str, after: str = "no-reset") -> str:
    """Said before touching the port: reading the ROM port stops the board's firmware."""
    if emulator:
        return (f"reading {port}: the emulated board is held in its ROM loader meanwhile "
                "(firmware stopped, DTLS sessions lost) and boots again when this is done")
    how = "resets it into" if before != "no-reset" else "needs it in"
    if after != "no-reset":
        return (f"reading {port}: this {how} the board's ROM loader, so the firmware stops "
                f"until the {after} when the read is done (a boot: the relay self-test runs)")
    return (f"reading {port}: this {how} the board's ROM loader, so the firmware stops; it "
            "stays there until reset (esptool --after hard-reset, or the EN button)")


def _read_board(port: str, baud: int | None, stub: bool, before: str,
                after: str = "no-reset") -> Source:
    from provisioning.encryption import keys_partition_of
    from provisioning.flow import SilentReporter, read_board_nvs

    with EsptoolBoard(port, baud, stub=stub, before=before, after=after) as board:
        table, part, data = read_board_nvs(board, SilentReporter())
    return Source(f"{port} (MAC {board.mac}, nvs at {part.offset:#x}, {part.size:#x} bytes)", data,
                  keys_partition_of(table) is not None)


@cli.group("service", context_settings=CONTEXT)
def service_group() -> None:
    """A technician's service actions on a board, through its ROM port (the USB cable)."""


@service_group.command("clear-relay-fault", context_settings=CONTEXT)
@click.option("--port", "-p", metavar="PORT", help="Serial device or pyserial URL (socket://HOST:N).")
@lab_options
@click.option("--target", "target_spec", metavar="emu-attach:FILE|board:...,rom=PORT|labgrid:PLACE",
              help="The board as the rig commands name it (its ROM port), instead of --port.")
@click.option("--nvs-keys", type=click.Path(dir_okay=False, path_type=Path),
              help="Encrypted NVS: the keys file provision-keys --encrypt wrote.")
@click.option("--hmac-key-file", "--hmac-key", "hmac_key",
              type=click.Path(dir_okay=False, path_type=Path),
              help="Encrypted NVS (HMAC scheme): the 32-byte eFuse HMAC key file.")
@click.option("--ledger", type=click.Path(dir_okay=False, path_type=Path),
              help="Append the service to this ledger FILE (key fingerprints only).")
@click.option("--json", "as_json", is_flag=True,
              help="One JSON object: {mac, identity, before: {relay_faults, relay_latch}, "
                   "written, after: {relay_faults: 0, relay_latch: 0}}.")
@click.option("--baud", "-b", type=click.IntRange(9600, 5_000_000), default=None,
              help="Switch to this baud rate after connecting.")
@click.option("--no-stub", is_flag=True, help="ROM loader only (no flasher stub).")
@click.option("--before", type=click.Choice(BEFORE_MODES), default="no-reset", show_default=True,
              help="esptool reset before connecting (default-reset for auto-reset boards).")
@click.option("--after", type=click.Choice(AFTER_MODES), default="hard-reset", show_default=True,
              help="esptool reset when done (hard-reset: the board boots and self-tests).")
@click.option("--quiet", "-q", is_flag=True, help="Only the final summary and errors.")
def service_clear_relay_fault(
    port: str | None, target_spec: str | None, nvs_keys: Path | None, hmac_key: Path | None,
    ledger: Path | None, as_json: bool, baud: int | None, no_stub: bool, before: str,
    after: str, quiet: bool,
) -> None:
    """Clear the relay fault count and the SAFETY_RELAY_FAULT latch (SAFE-RELAY "Service").

    Only after the relay is repaired: reads the board's NVS through its ROM loader, rewrites
    safety/relay_faults and safety/relay_latch to 0 (every other key kept, in the same
    power-cut-safe write order as provisioning), verifies it and resets the board, which
    boots afresh: its relay self-test decides whether it reaches SAFETY_NORMAL.
    """
    from provisioning import service

    if target_spec is not None:
        if port is not None:
            raise UsageError("give the board once: --port or --target")
        chosen = parse_target(target_spec)
        if chosen.rom is None:
            raise UsageError(f"--target {target_spec}: it names no ROM port (add rom=PORT)")
        port = chosen.rom
    if port is None:
        raise UsageError("give --port PORT or --target TARGET (the board's ROM port)")
    if nvs_keys is not None and hmac_key is not None:
        raise UsageError("give the key material once: --nvs-keys or --hmac-key")
    keys = (read_keys_file(nvs_keys) if nvs_keys is not None
            else read_hmac_key_file(hmac_key) if hmac_key is not None else None)
    reporter = ConsoleReporter(quiet=quiet)
    reporter.step(f"connecting to {port}")
    with EsptoolBoard(port, baud, stub=not no_stub, before=before, after=after) as board:
        result = service.clear_relay_fault(board, keys, reporter)
    was = {"relay_faults": result.before.count, "relay_latch": int(result.before.latched)}
    if as_json:
        click.echo(json.dumps({"mac": str(result.mac), "identity": result.identity,
                               "before": was, "written": result.written,
                               "after": {"relay_faults": 0, "relay_latch": 0}}))
    elif result.written:
        click.echo(f"cleared the relay fault of {result.identity}: relay faults "
                   f"{was['relay_faults']} -> 0, latch {was['relay_latch']} -> 0; nvs "
                   f"{result.partition.offset:#x}+{result.partition.size:#x} written and "
                   "verified, every other key kept")
    else:
        click.echo(f"{result.identity}: no relay fault recorded (count 0, no latch); nothing "
                   "written")
    if after != "no-reset" and not as_json:
        click.echo("board reset: it boots afresh and runs its relay self-test")
    if ledger is not None:
        try:
            doc = ledger_mod.append(ledger, service.ledger_entry(result))
        except ledger_mod.LedgerError as exc:
            raise ProvisioningError(f"{exc} (the relay fault is cleared; add its record by "
                                    "hand)") from None
        click.echo(f"ledger: record {doc['seq']} in {ledger} ({doc['action']})",
                   err=as_json)


class BatchLines:
    """The batch's progress: each board's latest step on one line of a live table (a
    terminal), else lines prefixed with the port (a line per quarter of each phase)."""

    def __init__(self, ports: Sequence[str], quiet: bool) -> None:
        self.quiet = quiet
        self._lock = threading.Lock()
        self._status = {p: "waiting" for p in ports}
        self._quarters: dict[tuple[str, str], int] = {}
        self._live: Any = None
        if not quiet and sys.stderr.isatty():
            from rich.console import Console
            from rich.live import Live

            self._live = Live(self._render(), console=Console(stderr=True),
                              refresh_per_second=4, transient=False)

    def _render(self) -> Any:
        from rich.table import Table

        table = Table(box=None, show_header=False)
        for port, status in self._status.items():
            table.add_row(port, status)
        return table

    def __enter__(self) -> BatchLines:
        if self._live is not None:
            self._live.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._live is not None:
            self._live.__exit__(None, None, None)

    def _set(self, port: str, text: str, line: bool) -> None:
        if self.quiet:
            return
        with self._lock:
            self._status[port] = text
            if self._live is not None:
                self._live.update(self._render())
            elif line:
                click.echo(f"[{port}] {text}", err=True)

    def for_port(self, port: str) -> Reporter:
        lines = self

        class _Port:
            def step(self, message: str) -> None:
                lines._set(port, message, True)

            def progress(self, phase: str, done: int, total: int) -> None:
                if total <= 0:
                    return
                pct = min(100, done * 100 // total)
                key = (port, phase)
                new_quarter = lines._quarters.get(key, -1) < pct // 25
                lines._quarters[key] = max(lines._quarters.get(key, -1), pct // 25)
                lines._set(port, f"{phase} {pct}%", new_quarter)

        return _Port()


@cli.command("batch", context_settings=CONTEXT)
@click.option("--port", "-p", "ports", multiple=True, required=True, metavar="PORT",
              help="A board's serial device or socket:// URL, a glob such as '/dev/ttyUSB*', "
                   "or labgrid:PLACE (also labgrid:'bench-*', labgrid:tag=KEY=VALUE: held "
                   "for the batch, their rom ports used); repeatable.")
@lab_options
@click.option("--operator", "operators", multiple=True, metavar="NAME",
              help="Provision operator NAME on every board (own key per board); repeatable.")
@click.option("--ledger", "ledger_path", required=True,
              type=click.Path(dir_okay=False, path_type=Path),
              help="The ledger FILE: one record per board provisioned.")
@click.option("--credentials-dir", required=True,
              type=click.Path(file_okay=False, path_type=Path),
              help="One IDENTITY.json per board here (mode 0600; the folder is made 0700).")
@click.option("--rotate", is_flag=True, help="New robot key on every (provisioned) board.")
@click.option("--reprovision", is_flag=True,
              help="All new keys even on boards that are already provisioned.")
@click.option("--encrypt", is_flag=True,
              help="Encrypted NVS on every board (as provision-keys --encrypt); each board's "
                   "NVS keys go to IDENTITY-nvs-keys.bin in --credentials-dir.")
@click.option("--scheme", type=click.Choice(SCHEMES), default=DEFAULT_SCHEME, show_default=True,
              help="With --encrypt: flash-enc or hmac (each board gets its own eFuse HMAC "
                   "key, kept in IDENTITY-hmac-key.bin in --credentials-dir).")
@click.option("--key-bytes", type=int, default=DEFAULT_KEY_BYTES, show_default=True,
              help="PSK length in bytes (16..64).")
@click.option("--baud", "-b", type=click.IntRange(9600, 5_000_000), default=None,
              help="Switch to this baud rate after connecting.")
@click.option("--no-stub", is_flag=True, help="ROM loader only (no flasher stub).")
@click.option("--before", type=click.Choice(BEFORE_MODES), default="no-reset", show_default=True)
@click.option("--after", type=click.Choice(AFTER_MODES), default="no-reset", show_default=True)
@click.option("--quiet", "-q", is_flag=True, help="Only the final table and errors.")
def batch_cmd(
    ports: tuple[str, ...], operators: tuple[str, ...], ledger_path: Path,
    credentials_dir: Path, rotate: bool, reprovision: bool, encrypt: bool, scheme: str,
    key_bytes: int, baud: int | None, no_stub: bool, before: str, after: str, quiet: bool,
) -> None:
    """Provision several boards at once: a thread and an esptool connection per port.

    A board that fails (unplugged, wrong chip, already provisioned) does not stop the others;
    its row says what to do. Re-running the same command skips the boards already done
    (their credentials file matches what they hold) and finishes the rest.
    """
    from provisioning.batch import BatchRequest, describe_failures, expand_ports, run_batch
    from provisioning.flasher import captured_esptool_log

    if rotate and reprovision:
        raise UsageError("give --rotate or --reprovision, not both")
    check_rotate_alone(rotate, bool(operators))
    request = BatchRequest(
        ports=tuple(expand_ports(lab_ports(ports))),
        template=ProvisionRequest(operator_names=operators, rotate=rotate, key_bytes=key_bytes,
                                  encrypt=encrypt, scheme=scheme),
        credentials_dir=credentials_dir,
        ledger=ledger_path,
        reprovision=reprovision,
    )

    def open_board(port: str) -> EsptoolBoard:
        return EsptoolBoard(port, baud, stub=not no_stub, before=before, after=after)

    lines = BatchLines(request.ports, quiet)
    # esptool's logger is one global: silenced once for all the threads
    with captured_esptool_log(None), lines:
        rows = run_batch(request, open_board, lines.for_port)
    from rich.console import Console
    from rich.table import Table

    table = Table(box=None)
    for head in ("port", "MAC", "identity", "result", "time", "what next"):
        table.add_column(head)
    for r in rows:
        table.add_row(r.port, r.mac, r.identity, r.result, f"{r.seconds:.1f} s", r.advice)
    Console(width=200, soft_wrap=True).print(table)
    summary = describe_failures(rows)
    if any(not r.ok for r in rows):
        raise ProvisioningError(summary)
    click.echo(summary)


@cli.group("ledger", context_settings=CONTEXT)
def ledger_group() -> None:
    """Read a provisioning ledger written with --ledger FILE."""


@ledger_group.command("verify", context_settings=CONTEXT)
@click.argument("path", metavar="FILE", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--head", metavar="HASH",
              help="The last record's hash noted earlier: also catches a cut-off tail.")
def ledger_verify(path: Path, head: str | None) -> None:
    """Check every record's hash and chain; exit 1 naming each edited, removed or moved one."""
    verdict = ledger_mod.verify(path, head)
    if verdict.ok:
        click.echo(f"{path}: {verdict.records} records, chain intact; head {verdict.head}")
        return
    for problem in verdict.problems:
        click.echo(f"{path}: {problem}", err=True)
    raise ProvisioningError(
        f"{path}: {len(verdict.problems)} problem(s) in {verdict.records} records: the ledger "
        "was changed after it was written"
    )


@ledger_group.command("show", context_settings=CONTEXT)
@click.argument("path", metavar="FILE", type=click.Path(dir_okay=False, path_type=Path))
def ledger_show(path: Path) -> None:
    """Print the ledger as a table (robot key fingerprints shortened to 16 hex digits)."""
    from rich.console import Console
    from rich.table import Table

    table = Table(box=None)
    for head in ("#", "time", "action", "MAC", "identity", "robot key sha256", "encrypted",
                 "verify", "replaces"):
        table.add_column(head)
    for row in ledger_mod.table_rows(ledger_mod.read_records(path)):
        table.add_row(*row)
    Console(width=200, soft_wrap=True).print(table)


def main(argv: Sequence[str] | None = None) -> None:
    def entry() -> None:
        try:
            cli.main(args=argv, prog_name="provision-keys", standalone_mode=False)
        except click.exceptions.Abort:
            raise KeyboardInterrupt from None
        except click.ClickException as exc:
            raise UsageError(f"{exc.format_message()} (see provision-keys --help)") from None
        except UserError:
            raise
        except KeyboardInterrupt:
            raise
        except Exception as exc:
            # A bug: say where, never the exception text or a traceback (locals may hold keys).
            tb = exc.__traceback__
            while tb is not None and tb.tb_next is not None:
                tb = tb.tb_next
            where = f"{tb.tb_frame.f_code.co_filename}:{tb.tb_lineno}" if tb else "?"
            raise ProvisioningError(
                f"internal error {type(exc).__name__} at {where}; the board state is unknown: "
                "run `provision-keys inspect PORT` and report this"
            ) from None

    run_cli(entry)

