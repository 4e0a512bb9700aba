"""The captive portal application: every path, validation messages, hostile input, and no
stored password in any response."""

from __future__ import annotations

import html
from urllib.parse import quote

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_ref.wifi import AuthMode, ScanResult
from firmware_ref.wifi.manager import portal_busy_reason
from firmware_ref.wifi.portal import (
    PROBE_PATHS,
    CaptivePortal,
    HttpRequest,
    HttpResponse,
    PortalNotice,
)

STORED_PASSWORD = "stored-secret-passphrase"
HOSTILE = '<script>alert("x")</script>&"\''


class Sink:
    def __init__(self, fail: bool = False) -> None:
        self.saved: list[tuple[str, str]] = []
        self.restarts = 0
        self.fail = fail

    def save(self, ssid: str, password: str) -> None:
        if self.fail:
            raise OSError("flash write failed")
        self.saved.append((ssid, password))

    def restart(self) -> None:
        self.restarts += 1


def portal(sink: Sink, networks: list[ScanResult] | None = None) -> CaptivePortal:
    nets = (
        networks
        if networks is not None
        else [
            ScanResult("HomeNet", -48, AuthMode.WPA2_PSK),
            ScanResult(HOSTILE[:32], -60, AuthMode.WPA2_PSK),
            ScanResult("Cafe", -80, AuthMode.OPEN),
            ScanResult("HomeNet", -70, AuthMode.WPA2_PSK),  # a second BSS of the same network
            ScanResult("", -30, AuthMode.WPA2_PSK),  # hidden
        ]
    )
    return CaptivePortal(
        ap_ssid="RobotPlatform_B3C4",
        portal_host="192.168.4.1",
        networks=lambda: nets,
        save=sink.save,
        restart=sink.restart,
        notice=PortalNotice("HomeNet", "the passphrase was refused"),
    )


def get(path: str, method: str = "GET") -> HttpRequest:
    p, _, q = path.partition("?")
    return HttpRequest(method, path, p, q, (1, 1), (("host", "192.168.4.1"),))


def post(
    body: bytes, path: str = "/connect", ctype: str = "application/x-www-form-urlencoded"
) -> HttpRequest:
    # the form's own POST: a browser names the page's origin
    headers = (("host", "192.168.4.1"), ("content-type", ctype), ("origin", "http://192.168.4.1"))
    return HttpRequest("POST", path, path, "", (1, 1), headers, body)


def form(ssid: str, password: str) -> bytes:
    return f"ssid={quote(ssid)}&password={quote(password)}".encode()


def text(resp: HttpResponse) -> str:
    return resp.to_bytes().decode("utf-8")


@pytest.mark.req("PROV-WIFI")
def test_the_page_lists_networks_escaped_and_has_a_phone_sized_form() -> None:
    resp = portal(Sink()).handle(get("/"))
    page = text(resp)
    assert resp.status == 200
    assert '<meta name="viewport" content="width=device-width, initial-scale=1">' in page
    assert "<script" not in page  # works without JavaScript, and none is injected
    assert "&lt;script&gt;alert(&quot;x&quot;)&lt;/script&gt;" in page
    assert page.count("<span>HomeNet</span>") == 1  # deduplicated, strongest first
    assert page.index("HomeNet") < page.index("Cafe")
    assert "open: not supported" in page
    assert '<form method="post" action="/connect">' in page
    assert 'name="ssid"' in page and 'name="password" type="password"' in page
    assert "Could not join <b>HomeNet</b>: the passphrase was refused" in page
    assert f'href="/?ssid={quote(HOSTILE[:32], safe="")}"' in page


def test_a_network_link_prefills_the_ssid_escaped() -> None:
    page = text(portal(Sink()).handle(get("/?ssid=" + quote('a"><b>'))))
    assert 'value="a&quot;&gt;&lt;b&gt;"' in page
    assert text(portal(Sink()).handle(get("/?ssid=%ff"))).count('value=""') == 1


@pytest.mark.parametrize("path", [*sorted(PROBE_PATHS), "/anything/else", "/index.php"])
def test_probes_and_unknown_pages_redirect_to_the_portal(path: str) -> None:
    resp = portal(Sink()).handle(get(path))
    assert resp.status == 302
    assert ("Location", "http://192.168.4.1/") in resp.headers


def test_head_favicon_and_other_methods() -> None:
    p = portal(Sink())
    assert p.handle(get("/", "HEAD")).status == 200
    assert p.handle(get("/favicon.ico")).status == 404
    resp = p.handle(get("/", "PUT"))
    assert resp.status == 405 and ("Allow", "GET, HEAD, POST") in resp.headers
    assert p.handle(post(form("a", "12345678"), path="/elsewhere")).status == 404


@pytest.mark.req("PROV-WIFI")
def test_valid_credentials_are_saved_and_the_board_restarts() -> None:
    sink = Sink()
    p = portal(sink)
    resp = p.handle(post(form("Home Net é", "correct horse battery")))
    assert resp.status == 200 and "restarting" in text(resp).lower()
    assert "Home Net é" in text(resp)
    assert sink.saved == [("Home Net é", "correct horse battery")]
    assert sink.restarts == 1
    assert "correct horse battery" not in text(resp)
    again = p.handle(post(form("Other", "another passphrase")))
    assert again.status == 503 and sink.saved == [("Home Net é", "correct horse battery")]


def test_a_raw_64_hex_key_is_accepted() -> None:
    sink = Sink()
    assert portal(sink).handle(post(form("lab", "aB" * 32))).status == 200
    assert sink.saved == [("lab", "aB" * 32)]


@pytest.mark.parametrize(
    ("ssid", "password", "message"),
    [
        ("", "12345678", "Enter the network name"),
        ("x" * 33, "12345678", "33 bytes long; Wi-Fi allows at most 32"),
        ("é" * 17, "12345678", "34 bytes long"),
        ("a\x00b", "12345678", "control character"),
        ("lab", "1234567", "7 characters; WPA2 needs at least 8"),
        ("lab", "x" * 65, "65 characters; WPA2 allows at most 63"),
        ("lab", "g" * 64, "64 hex digits"),
        ("lab", "pässwörd123", "printable ASCII"),
        ("lab", "tab\there1", "printable ASCII"),
    ],
)
def test_invalid_credentials_get_a_clear_error_and_nothing_is_saved(
    ssid: str, password: str, message: str
) -> None:
    sink = Sink()
    resp = portal(sink).handle(post(form(ssid, password)))
    assert resp.status == 400
    assert message in text(resp)
    assert 'role="alert"' in text(resp)
    assert sink.saved == [] and sink.restarts == 0
    if len(password) >= 3:
        assert password not in text(resp) or password in ssid


@pytest.mark.parametrize(
    ("body", "ctype", "message"),
    [
        (b"ssid=%ff%fe&password=12345678", None, "not valid UTF-8"),
        (b"ssid=\xff&password=12345678", None, "not valid UTF-8"),
        (b"ssid=a&ssid=b&password=12345678", None, "twice"),
        (b"ssid=a", None, "needs both"),
        (b"", None, "needs both"),
        (b'{"ssid": "a"}', "application/json", "x-www-form-urlencoded"),
        (b"--b\r\n", "multipart/form-data; boundary=b", "x-www-form-urlencoded"),
    ],
)
def test_malformed_forms_are_refused(body: bytes, ctype: str | None, message: str) -> None:
    sink = Sink()
    req = post(body, ctype=ctype or "application/x-www-form-urlencoded")
    resp = portal(sink).handle(req)
    assert resp.status == 400 and message in text(resp)
    assert sink.saved == []


def test_a_failed_save_changes_nothing_and_does_not_restart() -> None:
    sink = Sink(fail=True)
    p = portal(sink)
    resp = p.handle(post(form("lab", "12345678")))
    assert resp.status == 500 and "nothing was changed" in text(resp)
    assert sink.restarts == 0 and not p.restarting


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400), st.sampled_from(["/", "/connect"]))
def test_any_form_body_gets_an_answer_and_saves_only_valid_credentials(
    body: bytes, path: str
) -> None:
    sink = Sink()
    resp = portal(sink).handle(post(body, path=path))
    assert resp.status in (200, 400)
    resp.to_bytes()
    for ssid, password in sink.saved:
        assert 1 <= len(ssid.encode()) <= 32
        assert 8 <= len(password) <= 64


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=40))
def test_any_scanned_ssid_is_escaped(ssid: str) -> None:
    page = text(portal(Sink(), [ScanResult(ssid, -50, AuthMode.WPA2_PSK)]).handle(get("/")))
    body = page.split("<body>", 1)[1]
    assert "<script" not in body.lower()
    if ssid:
        shown = body.split("<span>", 1)[1].split("</span>", 1)[0]
        assert shown == html.escape(ssid)  # the name as text, never as markup
        assert html.unescape(shown) == ssid


def test_no_response_ever_contains_the_stored_password() -> None:
    sink = Sink()
    p = portal(sink)
    requests = [get(path) for path in ["/", "/?ssid=x", "/generate_204", "/favicon.ico"]]
    requests += [post(form("HomeNet", "short")), post(b"garbage")]
    for req in requests:
        assert STORED_PASSWORD not in text(p.handle(req))


def test_a_post_from_another_sites_page_is_refused() -> None:
    sink = Sink()
    p = portal(sink)
    body = form("HomeNet", "correct horse battery")
    foreign = post(body)
    foreign = HttpRequest(foreign.method, foreign.target, foreign.path, "", (1, 1),
                          (*foreign.headers[:-1], ("origin", "http://evil.example")),
                          body)  # fmt: skip
    resp = p.handle(foreign)
    assert resp.status == 403 and "robot's own page" in text(resp)
    assert sink.saved == [] and sink.restarts == 0
    own = HttpRequest("POST", "/connect", "/connect", "", (1, 1),
                      (*foreign.headers[:-1], ("origin", "http://192.168.4.1")), body)  # fmt: skip
    assert p.handle(own).status == 200 and sink.saved == [("HomeNet", "correct horse battery")]


@pytest.mark.parametrize(
    "where",
    [
        (),  # says nothing about where the form came from (curl, a script): not the form
        (("origin", "null"),),  # a sandboxed or privacy-stripped page
        (("origin", "http://192.168.4.1.evil.example"),),
        (("referer", "http://evil.example/?http://192.168.4.1/"),),
        (("referer", "http://192.168.4.1.evil.example/"),),
        (("origin", "http://evil.example"), ("referer", "http://192.168.4.1/")),
    ],
)
def test_a_post_that_is_not_the_portals_own_form_is_refused(
    where: tuple[tuple[str, str], ...],
) -> None:
    sink = Sink()
    p = portal(sink)
    body = form("HomeNet", "correct horse battery")
    headers = (("host", "192.168.4.1"), ("content-type", "application/x-www-form-urlencoded"))
    resp = p.handle(HttpRequest("POST", "/connect", "/connect", "", (1, 1), headers + where, body))
    assert resp.status == 403 and "robot's own page" in text(resp)
    assert sink.saved == [] and sink.restarts == 0 and p.refused_cross_site == 1


def test_a_referer_from_the_portal_page_is_enough_without_origin() -> None:
    sink = Sink()
    p = portal(sink)
    headers = (
        ("host", "192.168.4.1"),
        ("content-type", "application/x-www-form-urlencoded"),
        ("referer", "http://192.168.4.1/?ssid=HomeNet"),
    )
    body = form("HomeNet", "correct horse battery")
    request = HttpRequest("POST", "/connect", "/connect", "", (1, 1), headers, body)
    assert p.handle(request).status == 200
    assert sink.restarts == 1


@pytest.mark.parametrize(
    ("motors_stopped", "holder", "why"),
    [(False, "", "the motors are being driven"),
     (True, "op-alice", "an operator holds control of the robot"),
     (False, "op-alice", "the motors are being driven")],
)  # fmt: skip
def test_a_submit_while_driving_or_under_authority_is_refused_with_a_page(
    motors_stopped: bool, holder: str, why: str
) -> None:
    sink = Sink()
    p = portal(sink)
    state = {"busy": portal_busy_reason(motors_stopped, holder)}
    p.busy = lambda: state["busy"]
    resp = p.handle(post(form("HomeNet", "correct horse battery")))
    page = text(resp)
    assert resp.status == 409 and f"Not saved: {why}." in page and "Nothing was changed" in page
    assert '<form method="post" action="/connect">' in page and 'value="HomeNet"' in page
    assert "correct horse battery" not in page
    assert sink.saved == [] and sink.restarts == 0 and p.refused_busy == 1
    state["busy"] = portal_busy_reason(True, "")  # parked, authority released
    assert p.handle(post(form("HomeNet", "correct horse battery"))).status == 200
    assert sink.restarts == 1
