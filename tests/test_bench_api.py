import pytest
from hypothesis import given
from hypothesis import strategies as st

from rig.emulator.bench_api import (
    BenchApiError,
    BenchApiServer,
    BenchClient,
    Dispatcher,
    LineBuffer,
    LineTooLong,
    parse_request,
)


def test_round_trip_over_loopback() -> None:
    state = {"pressed": False}

    def press(args: dict[str, object]) -> dict[str, object]:
        state["pressed"] = bool(args["pressed"])
        return dict(state)

    server = BenchApiServer(Dispatcher({"button": press}))
    server.start()
    try:
        with BenchClient(server.address) as client:
            assert client.call("button", pressed=True) == {"pressed": True}
            with pytest.raises(BenchApiError, match="unknown op 'nope'"):
                client.call("nope")
            with pytest.raises(BenchApiError, match="button: 'pressed'"):
                client.call("button")
    finally:
        server.stop()


@pytest.mark.parametrize(
    ("line", "message"),
    [(b"{", "not JSON"), (b"[1]", "JSON object"), (b'{"op": 3}', '"op"'), (b"\xff", "not JSON")],
)
def test_malformed_requests_get_clear_errors(line: bytes, message: str) -> None:
    with pytest.raises(BenchApiError, match=message):
        parse_request(line)


def test_overlong_line_is_refused() -> None:
    buf = LineBuffer()
    (refused,) = buf.feed(b"x" * 70_000)
    assert isinstance(refused, LineTooLong) and "longer than" in str(refused)


@given(st.binary(max_size=300))
def test_dispatcher_never_raises_on_garbage(data: bytes) -> None:
    d = Dispatcher({"ping": lambda args: "pong"})
    for line in data.split(b"\n"):
        d.handle_line(line)


def test_an_operation_that_crashes_is_an_error_reply_and_the_server_lives_on() -> None:
    def boom(args: dict[str, object]) -> None:
        raise RuntimeError("board thread gone")

    server = BenchApiServer(Dispatcher({"boom": boom, "ok": lambda args: 1}))
    server.start()
    try:
        with BenchClient(server.address) as client:
            with pytest.raises(BenchApiError, match="boom failed: RuntimeError: board thread gone"):
                client.call("boom")
            assert client.call("ok") == 1
    finally:
        server.stop()
