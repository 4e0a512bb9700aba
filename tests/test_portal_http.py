"""The portal's sans-I/O HTTP/1.1 request parser: framing, limits and hostile bytes."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_ref.wifi.portal import (
    MAX_BODY_BYTES,
    MAX_HEAD_BYTES,
    HttpParseError,
    HttpRequestParser,
    HttpResponse,
)


def parse(data: bytes, chunk: int | None = None) -> list[object]:
    parser = HttpRequestParser()
    out: list[object] = []
    pieces = [data] if chunk is None else [data[i : i + chunk] for i in range(0, len(data), chunk)]
    for piece in pieces:
        parser.receive_data(piece)
        while (event := parser.next_event()) is not None:
            out.append(event)
    return out


def status_of(data: bytes) -> int:
    with pytest.raises(HttpParseError) as info:
        parse(data)
    return info.value.status


def test_a_get_split_byte_by_byte_parses_the_same() -> None:
    raw = b"GET /?ssid=Home%20Net HTTP/1.1\r\nHost: 192.168.4.1\r\nUser-Agent: x\r\n\r\n"
    whole, bytewise = parse(raw), parse(raw, chunk=1)
    assert whole == bytewise and len(whole) == 1
    req = whole[0]
    assert req.method == "GET" and req.path == "/" and req.query == "ssid=Home%20Net"  # type: ignore[attr-defined]
    assert req.header("HOST") == "192.168.4.1"  # type: ignore[attr-defined]
    assert req.version == (1, 1)  # type: ignore[attr-defined]


def test_a_post_body_waits_for_content_length_and_pipelined_requests_follow() -> None:
    body = b"ssid=a&password=12345678"
    raw = (
        b"POST /connect HTTP/1.1\r\nHost: h\r\nContent-Length: "
        + str(len(body)).encode()
        + b"\r\n\r\n"
        + body
        + b"GET /generate_204 HTTP/1.0\r\n\r\n"
    )
    tail = b"GET /generate_204 HTTP/1.0\r\n\r\n"
    head_end = raw.index(b"\r\n\r\n") + 4
    parser = HttpRequestParser()
    parser.receive_data(raw[: head_end + len(body) - 1])  # the head, the body less one byte
    assert parser.next_event() is None  # a complete head is not a request without its body
    parser.receive_data(raw[head_end + len(body) - 1 : -len(tail)])  # the body's last byte
    post = parser.next_event()
    assert post is not None and post.method == "POST" and post.body == body  # type: ignore[attr-defined]
    assert parser.next_event() is None
    events = parse(raw)
    assert [e.method for e in events] == ["POST", "GET"]  # type: ignore[attr-defined]
    assert events[0].body == body  # type: ignore[attr-defined]
    assert events[1].path == "/generate_204"  # type: ignore[attr-defined]


def test_bare_lf_line_endings_and_absolute_form_targets_are_accepted() -> None:
    (req,) = parse(b"GET http://connectivitycheck.gstatic.com/generate_204 HTTP/1.1\nHost: x\n\n")
    assert req.path == "/generate_204"  # type: ignore[attr-defined]


@pytest.mark.parametrize(
    ("raw", "status"),
    [
        (b"GET / HTTP/1.1\r\n\r\n", 400),  # no Host
        (b"GET / HTTP/1.1\r\nHost: a\r\nHost: b\r\n\r\n", 400),
        (b"GET / HTTP/2.0\r\nHost: a\r\n\r\n", 505),
        (b"GET / HTTP/1.1 extra\r\nHost: a\r\n\r\n", 400),
        (b"GET / FTP/1.1\r\nHost: a\r\n\r\n", 400),
        (b"G(T / HTTP/1.1\r\nHost: a\r\n\r\n", 400),
        (b"GET nopath HTTP/1.1\r\nHost: a\r\n\r\n", 400),
        (b"GET /\xff HTTP/1.1\r\nHost: a\r\n\r\n", 400),
        (b"GET / HTTP/1.1\r\nHost: a\r\n folded\r\n\r\n", 400),
        (b"GET / HTTP/1.1\r\nHost a\r\n\r\n", 400),
        (b"GET / HTTP/1.1\r\nHost: a\x00b\r\n\r\n", 400),
        (b"POST / HTTP/1.1\r\nHost: a\r\nTransfer-Encoding: chunked\r\n\r\n", 501),
        (b"POST / HTTP/1.1\r\nHost: a\r\nContent-Length: 1\r\nContent-Length: 2\r\n\r\n", 400),
        (b"POST / HTTP/1.1\r\nHost: a\r\nContent-Length: -1\r\n\r\n", 400),
        (b"POST / HTTP/1.1\r\nHost: a\r\nContent-Length: 99999999999999\r\n\r\n", 413),
        (
            b"POST / HTTP/1.1\r\nHost: a\r\nContent-Length: "
            + str(MAX_BODY_BYTES + 1).encode()
            + b"\r\n\r\n",
            413,
        ),
        (b"GET / HTTP/1.1\r\nHost: a\r\nX: " + b"a" * MAX_HEAD_BYTES + b"\r\n\r\n", 431),
        (b"GET / HTTP/1.1\r\nHost: a\r\n" + b"X-A: b\r\n" * 60 + b"\r\n", 431),
        (b"\r\n\r\n", 400),
    ],
)
def test_malformed_or_oversized_requests_get_the_right_status(raw: bytes, status: int) -> None:
    assert status_of(raw) == status


def test_an_endless_head_is_refused_without_buffering_it_all() -> None:
    parser = HttpRequestParser()
    with pytest.raises(HttpParseError) as info:
        for _ in range(1000):
            parser.receive_data(b"A" * 1024)
            parser.next_event()
    assert info.value.status == 431
    assert len(parser._buf) == 0
    parser.receive_data(b"more")
    assert parser.next_event() is None  # dead: the host answers and closes


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=3000), st.integers(1, 64))
def test_random_bytes_raise_only_http_parse_errors(data: bytes, chunk: int) -> None:
    try:
        parse(data, chunk)
    except HttpParseError as exc:
        assert 400 <= exc.status <= 505


@settings(max_examples=200, deadline=None)
@given(
    st.sampled_from(["GET", "POST", "HEAD", "PUT"]),
    st.text(alphabet=st.characters(min_codepoint=0x21, max_codepoint=0x7E), max_size=60),
    st.lists(
        st.tuples(
            st.from_regex(r"[A-Za-z-]{1,12}", fullmatch=True),
            st.text(alphabet=st.characters(min_codepoint=0x20, max_codepoint=0x7E), max_size=40),
        ),
        max_size=8,
    ),
)
def test_well_formed_requests_round_trip(
    method: str, path: str, headers: list[tuple[str, str]]
) -> None:
    headers = [
        (k, v)
        for k, v in headers
        if k.lower() not in ("host", "content-length", "transfer-encoding")
    ]
    lines = [f"{method} /{path} HTTP/1.1", "Host: portal"] + [f"{k}: {v}" for k, v in headers]
    (req,) = parse(("\r\n".join(lines) + "\r\n\r\n").encode())
    assert req.method == method  # type: ignore[attr-defined]
    assert req.target.startswith("/")  # type: ignore[attr-defined]
    for k, v in headers:
        assert (k.lower(), v.strip(" \t")) in req.headers  # type: ignore[attr-defined]


def test_responses_close_the_connection_and_carry_security_headers() -> None:
    raw = HttpResponse(200, b"<p>x</p>").to_bytes()
    head = raw.split(b"\r\n\r\n", 1)[0].decode()
    assert head.startswith("HTTP/1.1 200 OK")
    assert "Content-Length: 8" in head and "Connection: close" in head
    assert "Cache-Control: no-store" in head and "Content-Security-Policy:" in head
    assert HttpResponse(200, b"abc").to_bytes(head_only=True).endswith(b"\r\n\r\n")
