"""The first-boot captive portal: a sans-I/O HTTP/1.1 request parser and the portal application.

Bytes in, :class:`HttpRequest` out; a request in, an :class:`HttpResponse` out. It knows
nothing of sockets, threads, the radio or NVS (credentials leave through a ``save`` callback).
"""

from __future__ import annotations

import html
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import NoReturn
from urllib.parse import parse_qsl, quote

from firmware_ref.wifi.credentials import (
    SSID_MAX_BYTES,
    WifiProblem,
    passphrase_problem,
    ssid_problem,
)
from firmware_ref.wifi.radio import JOINABLE_AUTH, ScanResult

MAX_HEAD_BYTES = 4096  # request line + headers
MAX_BODY_BYTES = 1024  # the form is < 300 bytes even fully percent-encoded
MAX_HEADERS = 48
MAX_LISTED_NETWORKS = 20

_TOKEN = re.compile(rb"[!#$%&'*+\-.^_`|~0-9A-Za-z]+")
_VERSION = re.compile(rb"HTTP/(\d)\.(\d)")

# Probe paths phones and laptops fetch to detect a captive portal (Android, Apple, Windows,
# Firefox, ChromeOS); each is redirected to the portal so the OS pops its sign-in sheet.
PROBE_PATHS = frozenset(
    {
        "/generate_204",
        "/gen_204",
        "/hotspot-detect.html",
        "/library/test/success.html",
        "/connecttest.txt",
        "/ncsi.txt",
        "/redirect",
        "/canonical.html",
        "/success.txt",
        "/chrome-variations/seed",
    }
)


class HttpParseError(Exception):
    """The bytes are not an acceptable HTTP/1.x request; ``status`` is the answer to send."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


@dataclass(frozen=True)
class HttpRequest:
    method: str
    target: str
    path: str
    query: str
    version: tuple[int, int]
    headers: tuple[tuple[str, str], ...]  # names lower-cased
    body: bytes = b""

    def header(self, name: str) -> str | None:
        name = name.lower()
        for key, value in self.headers:
            if key == name:
                return value
        return None


class HttpRequestParser:
    """Feeds on a connection's bytes and yields complete requests (h11's shape, server side).

    Limits: head ``MAX_HEAD_BYTES`` (431), body ``MAX_BODY_BYTES`` (413), ``MAX_HEADERS``
    (431); no chunked bodies (501); HTTP/1.1 needs Host (400). After an error the parser is
    dead: the connection should answer the error and close.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._head: tuple[str, str, tuple[int, int], tuple[tuple[str, str], ...]] | None = None
        self._body_len = 0
        self.dead = False
        self._overflow = False

    def receive_data(self, data: bytes) -> None:
        if self.dead or self._overflow:
            return
        self._buf += data
        # memory stays bounded whatever a client sends; the next event reports the overflow
        if len(self._buf) > MAX_HEAD_BYTES + 4 + 2 * MAX_BODY_BYTES:
            self._overflow = True
            self._buf.clear()

    def _fail(self, status: int, message: str) -> NoReturn:
        self.dead = True
        self._buf.clear()
        raise HttpParseError(status, message)

    def next_event(self) -> HttpRequest | None:
        """The next complete request, or None until more data arrives."""
        if self.dead:
            return None
        if self._overflow:
            self._fail(431 if self._head is None else 413, "request too large")
        if self._head is None:
            end = self._buf.find(b"\r\n\r\n")
            sep = 4
            lf_end = self._buf.find(b"\n\n")
            if lf_end >= 0 and (end < 0 or lf_end < end):
                end, sep = lf_end, 2
            if end < 0:
                if len(self._buf) > MAX_HEAD_BYTES:
                    self._fail(431, "request head too large")
                return None
            if end > MAX_HEAD_BYTES:
                self._fail(431, "request head too large")
            head = bytes(self._buf[:end])
            del self._buf[: end + sep]
            self._head = self._parse_head(head)
        method, target, version, headers = self._head
        if len(self._buf) < self._body_len:
            return None
        body = bytes(self._buf[: self._body_len])
        del self._buf[: self._body_len]
        self._head = None
        self._body_len = 0
        path, _, query = target.partition("#")[0].partition("?")
        return HttpRequest(method, target, path or "/", query, version, headers, body)

    def _parse_head(
        self, head: bytes
    ) -> tuple[str, str, tuple[int, int], tuple[tuple[str, str], ...]]:
        lines = head.replace(b"\r\n", b"\n").split(b"\n")
        while lines and not lines[0]:
            lines.pop(0)  # RFC 9112 2.2: ignore empty lines before the request line
        if not lines:
            self._fail(400, "empty request")
        parts = lines[0].split(b" ")
        if len(parts) != 3 or not _TOKEN.fullmatch(parts[0]) or not parts[1]:
            self._fail(400, "malformed request line")
        version = _VERSION.fullmatch(parts[2])
        if version is None:
            self._fail(400, "malformed HTTP version")
        major, minor = int(version.group(1)), int(version.group(2))
        if major != 1:
            self._fail(505, "only HTTP/1.x is spoken here")
        raw_target = parts[1]
        if any(b <= 0x20 or b >= 0x7F for b in raw_target):
            self._fail(400, "request target has control or non-ASCII bytes")
        target = raw_target.decode("ascii")
        if target.startswith(("http://", "https://")):
            # absolute form (proxies, some probes): keep what follows the authority
            rest = target.split("://", 1)[1]
            slash = rest.find("/")
            target = rest[slash:] if slash >= 0 else "/"
        if not target.startswith("/"):
            self._fail(400, "request target must be a path")
        headers: list[tuple[str, str]] = []
        for line in lines[1:]:
            if line[:1] in (b" ", b"\t"):
                self._fail(400, "obsolete header line folding")
            name, colon, value = line.partition(b":")
            if not colon or not _TOKEN.fullmatch(name):
                self._fail(400, "malformed header line")
            if any((b < 0x20 and b != 0x09) or b == 0x7F for b in value):
                self._fail(400, "control character in a header value")
            headers.append((name.decode("ascii").lower(), value.strip(b" \t").decode("latin-1")))
            if len(headers) > MAX_HEADERS:
                self._fail(431, "too many header lines")
        names = [k for k, _ in headers]
        if (major, minor) >= (1, 1) and names.count("host") != 1:
            self._fail(400, "HTTP/1.1 needs exactly one Host header")
        if "transfer-encoding" in names:
            self._fail(501, "chunked or encoded bodies are not accepted; send Content-Length")
        lengths = {v for k, v in headers if k == "content-length"}
        if len(lengths) > 1:
            self._fail(400, "conflicting Content-Length headers")
        if lengths:
            (length,) = lengths
            if not length.isascii() or not length.isdigit():
                self._fail(400, "Content-Length is not a number")
            if len(length) > 9 or int(length) > MAX_BODY_BYTES:
                self._fail(413, f"request body over {MAX_BODY_BYTES} bytes")
            self._body_len = int(length)
        return parts[0].decode("ascii"), target, (major, minor), tuple(headers)


_REASONS = {
    200: "OK",
    204: "No Content",
    302: "Found",
    403: "Forbidden",
    400: "Bad Request",
    404: "Not Found",
    405: "Method Not Allowed",
    408: "Request Timeout",
    409: "Conflict",
    411: "Length Required",
    413: "Content Too Large",
    415: "Unsupported Media Type",
    422: "Unprocessable Content",
    431: "Request Header Fields Too Large",
    500: "Internal Server Error",
    501: "Not Implemented",
    503: "Service Unavailable",
    505: "HTTP Version Not Supported",
}

_SECURITY_HEADERS = (
    ("Cache-Control", "no-store"),
    ("X-Content-Type-Options", "nosniff"),
    ("X-Frame-Options", "DENY"),
    # same-origin: the form's own POST carries its Origin, which _submit checks
    ("Referrer-Policy", "same-origin"),
    (
        "Content-Security-Policy",
        "default-src 'none'; style-src 'unsafe-inline'; form-action 'self'; frame-ancestors 'none'",
    ),
)


@dataclass(frozen=True)
class HttpResponse:
    status: int
    body: bytes = b""
    content_type: str = "text/html; charset=utf-8"
    headers: tuple[tuple[str, str], ...] = ()

    def to_bytes(self, head_only: bool = False) -> bytes:
        reason = _REASONS.get(self.status, "Unknown")
        lines = [f"HTTP/1.1 {self.status} {reason}"]
        if self.body or self.status not in (204, 302):
            lines.append(f"Content-Type: {self.content_type}")
        lines.append(f"Content-Length: {len(self.body)}")
        lines.append("Connection: close")
        lines.extend(f"{k}: {v}" for k, v in (*_SECURITY_HEADERS, *self.headers))
        head = ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1")
        return head if head_only else head + self.body


def error_response(status: int, message: str) -> HttpResponse:
    """A plain-text answer to a request the parser refused."""
    return HttpResponse(status, (message + "\n").encode(), "text/plain; charset=utf-8")


class FormError(ValueError):
    """The submitted form is not a usable credential; the message is shown on the page."""


def check_ssid(ssid: str) -> None:
    match ssid_problem(ssid):
        case None:
            return
        case WifiProblem.SSID_EMPTY:
            raise FormError("Enter the network name (SSID).")
        case WifiProblem.SSID_TOO_LONG:
            raise FormError(
                f"The network name is {len(ssid.encode('utf-8', 'surrogatepass'))} bytes long; "
                f"Wi-Fi allows at most {SSID_MAX_BYTES}."
            )
        case _:
            raise FormError("The network name contains a control character; type it again.")


def check_passphrase(passphrase: str) -> None:
    n = len(passphrase)
    match passphrase_problem(passphrase):
        case None:
            return
        case WifiProblem.PSK_NOT_HEX:
            raise FormError(
                "A 64-character passphrase must be 64 hex digits (a raw WPA2 key); "
                "a typed passphrase has 8 to 63 characters."
            )
        case WifiProblem.PASSPHRASE_NOT_ASCII:
            raise FormError(
                "The passphrase may contain only printable ASCII characters (letters, digits, "
                "space and punctuation)."
            )
        case WifiProblem.PASSPHRASE_TOO_SHORT:
            raise FormError(f"The passphrase has {n} characters; WPA2 needs at least 8.")
        case _:
            raise FormError(
                f"The passphrase has {n} characters; WPA2 allows at most 63 (or 64 hex digits)."
            )


def parse_form(request: HttpRequest) -> tuple[str, str]:
    """(ssid, passphrase) of a POSTed form; FormError says what is wrong with it."""
    ctype = (request.header("content-type") or "").split(";")[0].strip().lower()
    if ctype != "application/x-www-form-urlencoded":
        raise FormError("The form must be sent as application/x-www-form-urlencoded.")
    try:
        text = request.body.decode("ascii")
        pairs = parse_qsl(text, keep_blank_values=True, encoding="utf-8", errors="strict")
    except UnicodeDecodeError:
        raise FormError("The form is not valid UTF-8; type the network name again.") from None
    except ValueError:
        raise FormError("The form could not be read; submit it again.") from None
    fields: dict[str, str] = {}
    for key, value in pairs:
        if key in fields:
            raise FormError(f"The form has the field {key!r} twice; submit it again.")
        fields[key] = value
    if "ssid" not in fields or "password" not in fields:
        raise FormError("The form needs both the network name and the passphrase.")
    ssid, passphrase = fields["ssid"], fields["password"]
    check_ssid(ssid)
    check_passphrase(passphrase)
    return ssid, passphrase


@dataclass(frozen=True)
class PortalNotice:
    """Why the portal is up, shown at the top of the page (never a password)."""

    failed_ssid: str | None = None
    reason: str = ""


_CSS = """
*{box-sizing:border-box}body{font:16px/1.4 system-ui,sans-serif;margin:0;padding:16px;
max-width:28rem;margin:auto;color:#222}h1{font-size:1.3rem;margin:.2rem 0 1rem}
ul{list-style:none;padding:0;margin:0 0 1rem}li a{display:flex;justify-content:space-between;
padding:.6rem;border:1px solid #ccc;border-radius:6px;margin-bottom:.4rem;color:#114;
text-decoration:none;word-break:break-all}label{display:block;margin:.6rem 0 .2rem}
input{width:100%;font-size:1rem;padding:.6rem;border:1px solid #888;border-radius:6px}
button{width:100%;margin-top:1rem;padding:.7rem;font-size:1rem;border:0;border-radius:6px;
background:#0a5;color:#fff}.err{background:#fee;border:1px solid #c33;padding:.6rem;
border-radius:6px}.note{background:#ffd;border:1px solid #cc3;padding:.6rem;border-radius:6px}
small{color:#555}
""".strip().replace("\n", "")


def _page(title: str, body: str) -> bytes:
    return (
        '<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{html.escape(title)}</title><style>{_CSS}</style></head>"
        f"<body>{body}</body></html>"
    ).encode()


def _bars(rssi_dbm: int) -> str:
    return "▂▄▆█"[: max(1, min(4, (rssi_dbm + 100) // 12))]


@dataclass
class CaptivePortal:
    """The portal application: pages, validation, and the hand-off of valid credentials.

    ``networks`` gives the latest scan; ``save(ssid, passphrase)`` writes both to NVS or
    raises OSError having written neither; ``restart`` is called once after a save (the
    firmware restarts a moment later, after this response went out).
    """

    ap_ssid: str
    portal_host: str
    networks: Callable[[], Sequence[ScanResult]]
    save: Callable[[str, str], None] = field(repr=False)
    restart: Callable[[], None] = field(repr=False)
    notice: PortalNotice = field(default_factory=PortalNotice)
    # Why a submit must not restart the robot now (it is driving, or an operator holds
    # authority), or None; see docs/wifi.md "Who may submit".
    busy: Callable[[], str | None] = field(default=lambda: None, repr=False)
    restarting: bool = False
    saves: int = 0
    refused_cross_site: int = 0
    refused_busy: int = 0

    def handle(self, request: HttpRequest) -> HttpResponse:
        path = request.path
        if request.method in ("GET", "HEAD"):
            if path in ("/", "/index.html"):
                return self._form_page(prefill=_query_ssid(request.query))
            if path == "/favicon.ico":
                return error_response(404, "no icon")
            # every probe, and any other page a phone asks for, leads to the portal
            return self._redirect()
        if request.method == "POST":
            if path not in ("/", "/connect"):
                return error_response(404, "nothing to post here; use the form at /")
            return self._submit(request)
        return HttpResponse(
            405,
            b"use GET or POST\n",
            "text/plain; charset=utf-8",
            (("Allow", "GET, HEAD, POST"),),
        )

    def _redirect(self) -> HttpResponse:
        return HttpResponse(302, headers=(("Location", f"http://{self.portal_host}/"),))

    def _submit(self, request: HttpRequest) -> HttpResponse:
        if self.restarting:
            return error_response(503, "the robot is restarting with the saved network")
        if not self._same_origin(request):
            # another site's page (or a DNS-rebinding one), or a client that does not say where
            # the form came from, posting into the robot: refused
            self.refused_cross_site += 1
            return error_response(
                403, f"submit the form from the robot's own page, http://{self.portal_host}/"
            )
        busy = self.busy()
        if busy is not None:
            # a restart would stop the robot and drop the operator's session: not now
            self.refused_busy += 1
            return self._form_page(
                prefill=_lenient_ssid(request.body),
                error=f"Not saved: {busy}. Nothing was changed; submit again once the robot "
                "stands still and no operator holds control.",
                status=409,
            )
        try:
            ssid, passphrase = parse_form(request)
        except FormError as exc:
            prefill = _lenient_ssid(request.body)
            return self._form_page(prefill=prefill, error=str(exc), status=400)
        try:
            self.save(ssid, passphrase)
        except OSError:
            return self._form_page(
                prefill=ssid,
                error="The credentials could not be saved to flash; nothing was changed. "
                "Try again, or power-cycle the robot.",
                status=500,
            )
        self.saves += 1
        self.restarting = True
        self.restart()
        body = (
            "<h1>Saved: restarting</h1>"
            f"<p>The robot is restarting and will join <b>{html.escape(ssid)}</b>.</p>"
            f"<p>If it cannot, the network <b>{html.escape(self.ap_ssid)}</b> comes back "
            "within a minute: join it again to correct the details.</p>"
        )
        return HttpResponse(200, _page("Restarting", body))

    def _same_origin(self, request: HttpRequest) -> bool:
        """The form's own POST: its Origin (every current browser sends one on a form POST),
        or without one its Referer (sent too: Referrer-Policy same-origin), names the
        portal. A request naming neither is refused as well, so a client cannot post into
        the robot just by leaving the header out."""
        own = f"http://{self.portal_host}"
        origin = request.header("origin")
        if origin is not None:
            return origin == own
        referer = request.header("referer")
        return referer is not None and (referer == own or referer.startswith(own + "/"))

    def _form_page(
        self, prefill: str = "", error: str | None = None, status: int = 200
    ) -> HttpResponse:
        parts = [f"<h1>Connect {html.escape(self.ap_ssid)} to Wi-Fi</h1>"]
        if self.notice.failed_ssid:
            parts.append(
                f'<p class="note">Could not join <b>{html.escape(self.notice.failed_ssid)}</b>'
                f"{': ' + html.escape(self.notice.reason) if self.notice.reason else ''}.</p>"
            )
        if error:
            parts.append(f'<p class="err" role="alert">{html.escape(error)}</p>')
        listed = _dedupe(self.networks())
        if listed:
            parts.append("<p>Networks in range (tap one to fill in its name):</p><ul>")
            for net in listed:
                lock = "" if net.auth in JOINABLE_AUTH else " <small>(open: not supported)</small>"
                parts.append(
                    f'<li><a href="/?ssid={quote(net.ssid, safe="")}">'
                    f"<span>{html.escape(net.ssid)}{lock}</span>"
                    f"<small>{_bars(net.rssi_dbm)} {net.rssi_dbm} dBm</small></a></li>"
                )
            parts.append("</ul>")
        else:
            parts.append("<p>No networks found yet; type the name below.</p>")
        parts.append(
            '<form method="post" action="/connect">'
            '<label for="ssid">Network name (SSID)</label>'
            f'<input id="ssid" name="ssid" maxlength="32" required autocapitalize="none" '
            f'autocomplete="off" value="{html.escape(prefill, quote=True)}">'
            '<label for="password">Passphrase</label>'
            '<input id="password" name="password" type="password" minlength="8" '
            'maxlength="64" required autocomplete="off">'
            "<small>8 to 63 characters, or the 64 hex digits of a raw key.</small>"
            '<button type="submit">Save and restart</button></form>'
        )
        return HttpResponse(status, _page(f"{self.ap_ssid} Wi-Fi setup", "".join(parts)))


def _dedupe(networks: Sequence[ScanResult]) -> list[ScanResult]:
    best: dict[str, ScanResult] = {}
    for net in networks:
        if net.ssid and (net.ssid not in best or net.rssi_dbm > best[net.ssid].rssi_dbm):
            best[net.ssid] = net
    return sorted(best.values(), key=lambda n: -n.rssi_dbm)[:MAX_LISTED_NETWORKS]


def _query_ssid(query: str) -> str:
    try:
        for key, value in parse_qsl(query, encoding="utf-8", errors="strict"):
            if key == "ssid" and len(value.encode()) <= SSID_MAX_BYTES:
                return value
    except (UnicodeDecodeError, ValueError):
        pass
    return ""


def _lenient_ssid(body: bytes) -> str:
    """The SSID to put back into the form after an error, if it is presentable."""
    try:
        return _query_ssid(body.decode("ascii"))
    except UnicodeDecodeError:
        return ""
