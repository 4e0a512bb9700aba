"""`rig send`: one control request (or a stream of velocity commands) to a robot or emulator.

A thin shell over rig.links.dtls_client (DTLS with the provision-keys credentials file) and
the plaintext port; prints each reply's result code. Knows nothing of the firmware.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable

import click

from firmware_ref.net.dtls_server import DTLS_CIPHERS
from firmware_ref.net.udp_plain import COMMAND_PORT
from rig.commands._target import default_credentials, resolve_target, target_option
from rig.commands._wire import f32
from rig.errors import UsageError, UserError
from rig.links import control_codec as cp
from rig.links.dtls_client import DtlsControlClient, load_credentials
from rig.links.plaintext import PlaintextLink

CIPHER_CHOICES = {"aes128": DTLS_CIPHERS[0], "aes256": DTLS_CIPHERS[1], "any": None}
REQUESTS = ("velocity", "release", "soft-stop", "reset", "confirm", "speed-limit", "ping")
# short spellings from the bench notes (`rig send vel 0.2 0 0`, `rig send stop`)
ALIASES = {"vel": "velocity", "stop": "soft-stop"}


def build_request(kind: str, values: tuple[float, ...], seq: int) -> cp.Request:
    """The request named on the command line; raises UsageError for wrong arguments."""

    def need(n_min: int, n_max: int) -> None:
        if not n_min <= len(values) <= n_max:
            want = str(n_min) if n_min == n_max else f"{n_min} to {n_max}"
            raise UsageError(f"'{kind}' takes {want} numbers, got {len(values)}")

    match kind:
        case "velocity":
            need(1, 3)
            vx, vy, wz = (*values, 0.0, 0.0)[:3]
            return cp.Velocity(seq, vx, vy, wz)
        case "speed-limit":
            need(1, 1)
            return cp.SetSpeedLimit(seq, values[0])
        case "ping":
            need(0, 1)
            return cp.Ping(seq, int(values[0]) if values else seq)
        case "release":
            need(0, 0)
            return cp.Release(seq)
        case "soft-stop":
            need(0, 0)
            return cp.SoftStop(seq)
        case "reset":
            need(0, 0)
            return cp.RecoveryRequest(seq)
        case "confirm":
            need(0, 0)
            return cp.RecoveryConfirm(seq)
    raise UsageError(f"unknown request {kind!r}; use one of {', '.join(REQUESTS)}")


def describe_reply(reply: cp.Reply, rtt_ms: float) -> str:
    holds = "holds authority" if reply.flags & cp.ReplyFlag.HOLDS_AUTHORITY else "no authority"
    resumed = ", resumed" if reply.flags & cp.ReplyFlag.RESUMED else ""
    return (
        f"seq {reply.seq}: {reply.result.name} ({holds}{resumed}) state {reply.state.name} "
        f"limit {reply.speed_limit_mps:.2f} m/s, {rtt_ms:.2f} ms"
    )


def reply_json(reply: cp.Reply, rtt_ms: float) -> str:
    return json.dumps(
        {
            "seq": reply.seq,
            "result": reply.result.name,
            "holds_authority": bool(reply.flags & cp.ReplyFlag.HOLDS_AUTHORITY),
            "resumed": bool(reply.flags & cp.ReplyFlag.RESUMED),
            "state": reply.state.name,
            "speed_limit_mps": f32(reply.speed_limit_mps),
            "token": reply.token,
            "rtt_ms": round(rtt_ms, 3),
        }
    )


@click.command("send", context_settings={"ignore_unknown_options": True})
@click.argument("request", type=click.Choice([*REQUESTS, *ALIASES]))
@click.argument("values", nargs=-1, type=float)
@target_option
@click.option(
    "--credentials",
    "credentials_path",
    type=click.Path(dir_okay=False),
    help="provision-keys credentials file (DTLS; default with --target: the one provision-keys "
    "saved for that board); not needed with --plaintext",
)
@click.option("--identity", help="PSK identity from the credentials file to use")
@click.option(
    "--role",
    type=click.Choice(["operator", "robot"]),
    help="use the first identity with this role (default: operator, else robot)",
)
@click.option("--host", help="robot address (default: the credentials file's, else 127.0.0.1)")
@click.option(
    "--port",
    type=click.IntRange(1, 65535),
    help="DTLS port (default: the credentials file's, else 5684), or the plaintext "
    "port with --plaintext (default 8888)",
)
@click.option(
    "--cipher",
    type=click.Choice(list(CIPHER_CHOICES)),
    default="any",
    show_default=True,
    help="offer only this AEAD suite",
)
@click.option("--plaintext", is_flag=True, help="send to the plaintext command port instead")
@click.option(
    "--repeat",
    type=click.IntRange(1),
    default=1,
    show_default=True,
    help="send the request this many times (a velocity stream keeps moving past "
    "the 500 ms cmd_vel timeout)",
)
@click.option("--interval-ms", type=click.FloatRange(0), default=100.0, show_default=True)
@click.option(
    "--timeout",
    "timeout_s",
    type=click.FloatRange(0.05),
    default=3.0,
    show_default=True,
    help="seconds to wait for the handshake and each reply",
)
@click.option("--json", "as_json", is_flag=True, help="one JSON object per reply")
def send(
    request: str,
    values: tuple[float, ...],
    target_spec: str | None,
    credentials_path: str | None,
    identity: str | None,
    role: str | None,
    host: str | None,
    port: int | None,
    cipher: str,
    plaintext: bool,
    repeat: int,
    interval_ms: float,
    timeout_s: float,
    as_json: bool,
) -> None:
    """Send REQUEST (velocity VX [VY [WZ]], release, soft-stop, reset, confirm, speed-limit MPS,
    ping [TOKEN]; vel and stop are short for velocity and soft-stop) and print the robot's
    reply. Exits 1 when the robot refuses the request (saying who holds authority when that
    is the reason)."""
    request = ALIASES.get(request, request)
    build_request(request, values, 1)  # argument errors before any network traffic
    show: Callable[[cp.Reply, float], str] = reply_json if as_json else describe_reply
    if target_spec is not None:
        # the target's addresses win over the credentials file's: it is the board in front of us
        info = resolve_target(target_spec)
        host = host or info.host
        port = port or (info.command_port if plaintext else info.dtls_port)
        if credentials_path is None and not plaintext:
            found = default_credentials(info)
            credentials_path = None if found is None else str(found)
    if plaintext:
        link = PlaintextLink(host or "127.0.0.1", port or COMMAND_PORT, timeout_s)
        try:
            _run(link.request, request, values, repeat, interval_ms, show, None)
        finally:
            link.close()
        return
    if credentials_path is None:
        raise UsageError("--credentials FILE is required for DTLS (or use --plaintext; with "
                         "--target, provision-keys' saved credentials for that board are used)")
    creds = load_credentials(credentials_path)
    chosen = CIPHER_CHOICES[cipher]
    client = DtlsControlClient.from_credentials(
        creds,
        identity=identity,
        role=role,
        host=host,
        port=port,
        ciphers=DTLS_CIPHERS if chosen is None else (chosen,),
        timeout_s=timeout_s,
    )
    try:
        elapsed = client.connect()
        if not as_json:
            click.echo(
                f"DTLS 1.2 {client.cipher} as {client.identity} to {client.host}:{client.port}, "
                f"handshake {elapsed * 1000:.2f} ms"
            )
        _run(client.request, request, values, repeat, interval_ms, show,
             lambda: _authority_holder(client))
    finally:
        client.close()


class CommandRefused(UserError):
    """The robot answered, but refused the request."""


OK_RESULTS = frozenset({cp.ResultCode.ACCEPTED, cp.ResultCode.CLAMPED})


def refusal_message(request: str, reply: cp.Reply, holder: str | None) -> str:
    """Why the robot refused ``request``, in words (the holder when authority is the reason)."""
    text = f"the robot refused {request}: {reply.result.name}"
    match reply.result:
        case cp.ResultCode.NOT_AUTHORITY:
            who = holder or "another session"
            text += f"; authority is held by {who} (it frees after 30 s idle or a release)"
        case cp.ResultCode.NOT_OPERATOR:
            text += "; this identity is not on the robot's operator allow-list"
        case cp.ResultCode.ESTOPPED | cp.ResultCode.NOT_NORMAL:
            text += f"; the robot is in {reply.state.name} (rig send reset, then confirm)"
        case cp.ResultCode.NOT_PENDING:
            text += "; no recovery is pending (send reset first)"
    return text


def _authority_holder(client: DtlsControlClient) -> str | None:
    """The holder named by the robot's telemetry on this session (waits up to 2 s for one)."""
    deadline = time.perf_counter() + 2.0
    try:
        while not client.telemetry and time.perf_counter() < deadline:
            client.pump(0.1)
    except UserError:
        return None
    return client.telemetry[-1].authority_holder if client.telemetry else None


def _run(
    do: Callable[[cp.Request], cp.Reply],
    request: str,
    values: tuple[float, ...],
    repeat: int,
    interval_ms: float,
    show: Callable[[cp.Reply, float], str],
    holder: Callable[[], str | None] | None,
) -> None:
    # request ids from the wall clock in ms: they keep growing across separate `rig send`
    # runs, which the plaintext port's per-peer replay window needs
    base = int(time.time() * 1000) & 0x7FFF_FFFF
    for n in range(repeat):
        message = build_request(request, values, base + n)
        t0 = time.perf_counter()
        reply = do(message)
        click.echo(show(reply, (time.perf_counter() - t0) * 1000.0))
        if reply.result not in OK_RESULTS:
            who = holder() if holder is not None and \
                reply.result is cp.ResultCode.NOT_AUTHORITY else None
            raise CommandRefused(refusal_message(request, reply, who))
        if n + 1 < repeat:
            time.sleep(interval_ms / 1000.0)
