"""deliver() against a real HTTP receiver on loopback: outcomes, signatures, timeouts, TLS.

The receiver is a threaded http.server on 127.0.0.1 (never any other address). Host names in
URLs are resolved by a test resolver to 127.0.0.1, and the ``no_name_lookups`` fixture makes
any other name lookup fail, so no test sends a DNS query and a second lookup behind the
guard's back (the DNS-rebinding hole) would fail the test.
"""

from __future__ import annotations

import email.utils
import http.server
import shutil
import socket
import ssl
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest

from backend.alarms.webhooks import (
    DeliveryOutcome,
    WebhookVerificationError,
    deliver,
    encode_body,
    generate_secret,
    new_message_id,
    next_attempt_delay_s,
    verify,
)

# The deadline that the timeout tests put to slow, trickling or hung peers.
TIMEOUT_S = 0.3
# The budget of attempts to a receiver that answers at once: these tests are about outcomes and
# signatures, and the first request of a run on a busy 2-core machine once took 0.47 s.
PROMPT_S = 2.0
DATA = {"tube": "T1", "segment": "S04", "chainage_m": 1234.5, "level": "critical"}


@dataclass(frozen=True)
class Received:
    """One request as the receiver saw it."""

    path: str
    headers: dict[str, str]
    body: bytes
    server_name: str | None


class _Handler(http.server.BaseHTTPRequestHandler):
    server: _Server

    def log_message(self, format: str, *args: object) -> None:  # noqa: A002
        """Quiet: the tests look at what was received, not at the log."""

    def do_POST(self) -> None:
        body = self.rfile.read(int(self.headers.get("content-length", "0")))
        self.server.received.append(
            Received(
                path=self.path,
                headers={k.lower(): v for k, v in self.headers.items()},
                body=body,
                server_name=getattr(self.connection, "server_name_seen", None),
            )
        )
        route = ROUTES.get(self.path.split("?")[0])
        if route is None:
            self._answer(404, b"no such route")
        else:
            route(self)

    def _answer(self, status: int, body: bytes = b"", **headers: str) -> None:
        self.send_response(status)
        for name, value in headers.items():
            self.send_header(name.replace("_", "-"), value)
        self.send_header("content-length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def _pause(self, seconds: float) -> None:
        # Waits on the stop event so that closing the receiver ends slow handlers at once.
        self.server.stopping.wait(seconds)


class _Server(http.server.ThreadingHTTPServer):
    daemon_threads = True
    received: list[Received]
    stopping: threading.Event


def _slow(h: _Handler) -> None:
    h._pause(1.5)
    h._answer(200, b"late")


def _trickle_headers(h: _Handler) -> None:
    # Each piece comes well within httpx's per-read timeout; only the attempt's total
    # deadline can stop this.
    h.wfile.write(b"HTTP/1.1 200 OK\r\n")
    h.wfile.flush()
    for i in range(60):
        if h.server.stopping.is_set():
            return
        h.wfile.write(f"x-pad-{i}: {i}\r\n".encode())
        h.wfile.flush()
        h._pause(0.05)
    h.wfile.write(b"content-length: 0\r\n\r\n")


def _trickle_body(h: _Handler) -> None:
    h.send_response(200)
    h.send_header("content-length", "60")
    h.end_headers()
    for _ in range(60):
        if h.server.stopping.is_set():
            return
        h.wfile.write(b"z")
        h.wfile.flush()
        h._pause(0.05)


def _busy_date(h: _Handler) -> None:
    when = email.utils.formatdate(time.time() + 120, usegmt=True)
    h._answer(503, b"maintenance", retry_after=when)


ROUTES: dict[str, Callable[[_Handler], None]] = {
    "/ok": lambda h: h._answer(200, b"thanks"),
    "/fail": lambda h: h._answer(500, b"boom"),
    "/slow": _slow,
    "/trickle-headers": _trickle_headers,
    "/trickle-body": _trickle_body,
    "/busy": lambda h: h._answer(429, b"slow down", retry_after="7"),
    "/busy-date": _busy_date,
    "/gone": lambda h: h._answer(410, b"gone"),
    "/redirect": lambda h: h._answer(302, b"", location="/ok"),
    "/big": lambda h: h._answer(200, b"a" * 100_000),
}


class Receiver:
    """A real HTTP(S) server on a loopback address, in a thread, for one test."""

    def __init__(self, address: str = "127.0.0.1", tls: ssl.SSLContext | None = None) -> None:
        server_class = _Server
        if ":" in address:
            server_class = type("_Server6", (_Server,), {"address_family": socket.AF_INET6})
        self.server = server_class((address, 0), _Handler)
        self.server.received = []
        self.server.stopping = threading.Event()
        self.address = address
        self.port = self.server.server_address[1]
        self.scheme = "http"
        if tls is not None:
            self.scheme = "https"
            self.server.socket = tls.wrap_socket(self.server.socket, server_side=True)
        # A short poll so that shutdown() at the end of each test returns at once.
        self._thread = threading.Thread(
            target=self.server.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True
        )

    @property
    def received(self) -> list[Received]:
        return self.server.received

    def url(self, path: str, host: str | None = None) -> str:
        shown = host or (f"[{self.address}]" if ":" in self.address else self.address)
        return f"{self.scheme}://{shown}:{self.port}{path}"

    def __enter__(self) -> Receiver:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.stopping.set()
        self.server.shutdown()
        self.server.server_close()


def loopback_resolver(host: str, port: int) -> list[str]:
    """Every name is 127.0.0.1: names in tests never reach DNS."""
    return ["127.0.0.1"]


@pytest.fixture(autouse=True)
def no_name_lookups(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """Fail any getaddrinfo of a non-numeric host; returns the names that were tried."""
    tried: list[str] = []
    real = socket.getaddrinfo

    def numeric_only(host, port, *args, **kwargs):  # type: ignore[no-untyped-def]
        try:
            return real(host, port, 0, 0, 0, socket.AI_NUMERICHOST)
        except socket.gaierror:
            tried.append(str(host))
            raise socket.gaierror(socket.EAI_NONAME, f"test forbids looking up {host}") from None

    monkeypatch.setattr(socket, "getaddrinfo", numeric_only)
    return tried


@pytest.fixture
def receiver() -> Iterator[Receiver]:
    with Receiver() as r:
        yield r


@pytest.fixture
def secret() -> str:
    return generate_secret()


def send(receiver: Receiver, path: str, secret: str, **kwargs):  # type: ignore[no-untyped-def]
    options = {"timeout_s": PROMPT_S, "allowed_hosts": {"127.0.0.1"}, **kwargs}
    msg_id = options.pop("msg_id", new_message_id())
    return deliver(receiver.url(path), [secret], msg_id, "alarm.raised", DATA, **options)


def test_200_is_delivered_and_the_receiver_verifies_it(receiver: Receiver, secret: str) -> None:
    attempt = send(receiver, "/ok", secret)
    assert attempt.outcome is DeliveryOutcome.DELIVERED
    assert attempt.status_code == 200 and attempt.error is None
    assert attempt.response_excerpt == "thanks"
    assert attempt.connected_address == "127.0.0.1"
    (got,) = receiver.received
    assert got.headers["content-type"] == "application/json"
    assert got.headers["webhook-id"] == attempt.msg_id
    assert int(got.headers["webhook-timestamp"]) == int(attempt.attempted_at.timestamp())
    assert verify(got.headers, got.body, secret).msg_id == attempt.msg_id
    assert got.body.startswith(b'{"type":"alarm.raised","timestamp":"')
    with pytest.raises(WebhookVerificationError):
        verify(got.headers, got.body, generate_secret())


def test_the_body_sent_is_the_body_signed(receiver: Receiver, secret: str) -> None:
    occurred_at = datetime(2026, 3, 1, 12, 0, 0, 250000, tzinfo=UTC)
    send(receiver, "/ok", secret, occurred_at=occurred_at)
    (got,) = receiver.received
    assert got.body == encode_body("alarm.raised", occurred_at, DATA)
    verify(got.headers, got.body, secret)
    with pytest.raises(WebhookVerificationError, match="signature"):
        verify(got.headers, got.body.replace(b"critical", b"warning"), secret)


def test_500_asks_for_a_retry(receiver: Receiver, secret: str) -> None:
    attempt = send(receiver, "/fail", secret)
    assert attempt.outcome is DeliveryOutcome.RETRY
    assert attempt.status_code == 500 and attempt.error == "HTTP 500"
    assert attempt.response_excerpt == "boom" and attempt.retry_after_s is None


def test_a_receiver_slower_than_the_timeout_is_a_retry(receiver: Receiver, secret: str) -> None:
    attempt = send(receiver, "/slow", secret, timeout_s=TIMEOUT_S)
    assert attempt.outcome is DeliveryOutcome.RETRY
    assert attempt.status_code is None and "timed out" in (attempt.error or "")
    assert TIMEOUT_S * 0.9 <= attempt.duration_s < TIMEOUT_S + 0.5


def test_trickled_headers_are_cut_off_at_the_total_deadline(
    receiver: Receiver, secret: str
) -> None:
    attempt = send(receiver, "/trickle-headers", secret, timeout_s=TIMEOUT_S)
    assert attempt.outcome is DeliveryOutcome.RETRY and attempt.status_code is None
    assert attempt.duration_s < TIMEOUT_S + 0.5


def test_a_2xx_with_a_trickled_body_counts_as_delivered(receiver: Receiver, secret: str) -> None:
    attempt = send(receiver, "/trickle-body", secret, timeout_s=TIMEOUT_S)
    assert attempt.outcome is DeliveryOutcome.DELIVERED and attempt.status_code == 200
    assert 0 < len(attempt.response_excerpt) < 60
    assert attempt.duration_s < TIMEOUT_S + 0.5


def test_429_retry_after_seconds_is_returned_and_sets_the_delay(
    receiver: Receiver, secret: str
) -> None:
    attempt = send(receiver, "/busy", secret)
    assert attempt.outcome is DeliveryOutcome.RETRY and attempt.status_code == 429
    assert attempt.retry_after_s == 7.0
    assert next_attempt_delay_s(3, attempt.retry_after_s) == 7.0


def test_503_retry_after_http_date_is_read(receiver: Receiver, secret: str) -> None:
    attempt = send(receiver, "/busy-date", secret)
    assert attempt.outcome is DeliveryOutcome.RETRY and attempt.status_code == 503
    assert attempt.retry_after_s is not None and 115 <= attempt.retry_after_s <= 121


def test_410_disables_the_endpoint(receiver: Receiver, secret: str) -> None:
    attempt = send(receiver, "/gone", secret)
    assert attempt.outcome is DeliveryOutcome.DISABLED and attempt.status_code == 410


def test_a_redirect_is_a_failure_and_is_not_followed(receiver: Receiver, secret: str) -> None:
    attempt = send(receiver, "/redirect", secret)
    assert attempt.outcome is DeliveryOutcome.RETRY and attempt.status_code == 302
    assert "not followed" in (attempt.error or "") and "/ok" in (attempt.error or "")
    assert [r.path for r in receiver.received] == ["/redirect"]


def test_the_response_excerpt_is_bounded(receiver: Receiver, secret: str) -> None:
    attempt = send(receiver, "/big", secret)
    assert attempt.outcome is DeliveryOutcome.DELIVERED
    assert attempt.response_excerpt == "a" * 500


def test_retries_of_one_message_keep_its_id_and_body(receiver: Receiver, secret: str) -> None:
    msg_id = new_message_id()
    occurred_at = datetime(2026, 3, 1, 12, tzinfo=UTC)
    first_try = datetime.now(UTC) - timedelta(seconds=120)
    attempts = [
        send(receiver, path, secret, msg_id=msg_id, occurred_at=occurred_at, now=now)
        for path, now in (
            ("/fail", first_try),
            ("/busy", first_try + timedelta(seconds=60)),
            ("/ok", first_try + timedelta(seconds=120)),
        )
    ]
    assert [a.outcome for a in attempts] == ["retry", "retry", "delivered"]
    assert {r.headers["webhook-id"] for r in receiver.received} == {msg_id}
    assert len({r.body for r in receiver.received}) == 1
    # Each attempt has its own timestamp, hence its own signature, and each one verifies.
    assert len({r.headers["webhook-timestamp"] for r in receiver.received}) == 3
    for got, attempt in zip(receiver.received, attempts, strict=True):
        assert verify(got.headers, got.body, secret, now=attempt.attempted_at).msg_id == msg_id


def test_during_rotation_either_secret_verifies(receiver: Receiver) -> None:
    old, new = generate_secret(), generate_secret()
    msg_id = new_message_id()
    deliver(
        receiver.url("/ok"),
        [new, old],
        msg_id,
        "alarm.cleared",
        DATA,
        timeout_s=PROMPT_S,
        allowed_hosts={"127.0.0.1"},
    )
    (got,) = receiver.received
    assert len(got.headers["webhook-signature"].split(" ")) == 2
    assert verify(got.headers, got.body, old).msg_id == msg_id
    assert verify(got.headers, got.body, new).msg_id == msg_id
    with pytest.raises(WebhookVerificationError):
        verify(got.headers, got.body, generate_secret())


def test_a_stale_attempt_is_refused_by_the_receiver(receiver: Receiver, secret: str) -> None:
    send(receiver, "/ok", secret, now=datetime.now(UTC) - timedelta(minutes=10))
    (got,) = receiver.received
    with pytest.raises(WebhookVerificationError, match="old"):
        verify(got.headers, got.body, secret)


def test_loopback_receiver_is_reachable_only_when_allowed(receiver: Receiver, secret: str) -> None:
    refused = send(receiver, "/ok", secret, allowed_hosts=set())
    assert refused.outcome is DeliveryOutcome.REJECTED and refused.status_code is None
    assert "127.0.0.1" in (refused.error or "") and "loopback" in (refused.error or "")
    assert receiver.received == []
    # Allowed by address, then by a name that resolves to loopback.
    assert send(receiver, "/ok", secret).outcome is DeliveryOutcome.DELIVERED
    by_name = deliver(
        receiver.url("/ok", host="control-room.test"),
        [secret],
        new_message_id(),
        "alarm.raised",
        DATA,
        timeout_s=PROMPT_S,
        allowed_hosts={"Control-Room.test"},
        resolve=loopback_resolver,
    )
    assert by_name.outcome is DeliveryOutcome.DELIVERED
    assert len(receiver.received) == 2


def test_the_request_goes_to_the_checked_address_with_the_urls_host(
    receiver: Receiver, secret: str, no_name_lookups: list[str]
) -> None:
    lookups: list[str] = []

    def counting(host: str, port: int) -> list[str]:
        lookups.append(host)
        return ["127.0.0.1"]

    attempt = deliver(
        receiver.url("/ok?source=test", host="control-room.test"),
        [secret],
        new_message_id(),
        "alarm.raised",
        DATA,
        timeout_s=PROMPT_S,
        allowed_hosts={"control-room.test"},
        resolve=counting,
    )
    assert attempt.outcome is DeliveryOutcome.DELIVERED
    # One lookup, the guard's; the HTTP client did not resolve the name again.
    assert lookups == ["control-room.test"] and no_name_lookups == []
    (got,) = receiver.received
    assert got.path == "/ok?source=test"
    assert got.headers["host"] == f"control-room.test:{receiver.port}"


def test_refused_and_invalid_urls_send_nothing(receiver: Receiver, secret: str) -> None:
    for url in (
        f"ftp://127.0.0.1:{receiver.port}/ok",
        f"http://user:pw@127.0.0.1:{receiver.port}/ok",
        "http:///ok",
    ):
        attempt = deliver(
            url,
            [secret],
            new_message_id(),
            "alarm.raised",
            DATA,
            timeout_s=TIMEOUT_S,
            allowed_hosts={"127.0.0.1"},
        )
        assert attempt.outcome is DeliveryOutcome.REJECTED, url
    assert receiver.received == []


def test_a_name_that_does_not_resolve_is_retried_later(secret: str) -> None:
    def failing(host: str, port: int) -> list[str]:
        raise socket.gaierror(socket.EAI_AGAIN, "temporary failure in name resolution")

    attempt = deliver(
        "https://control-room.test/hook",
        [secret],
        new_message_id(),
        "alarm.raised",
        DATA,
        timeout_s=TIMEOUT_S,
        allowed_hosts=(),
        resolve=failing,
    )
    assert attempt.outcome is DeliveryOutcome.RETRY and "does not resolve" in (attempt.error or "")


def test_a_hung_resolver_counts_against_the_timeout(secret: str) -> None:
    def hung(host: str, port: int) -> list[str]:
        time.sleep(1.0)
        return ["127.0.0.1"]

    attempt = deliver(
        "https://control-room.test/hook",
        [secret],
        new_message_id(),
        "alarm.raised",
        DATA,
        timeout_s=TIMEOUT_S,
        allowed_hosts={"control-room.test"},
        resolve=hung,
    )
    assert attempt.outcome is DeliveryOutcome.RETRY and "longer than" in (attempt.error or "")
    assert attempt.duration_s < TIMEOUT_S + 0.3


def test_nothing_listening_is_a_retry(secret: str) -> None:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    attempt = deliver(
        f"http://127.0.0.1:{port}/ok",
        [secret],
        new_message_id(),
        "alarm.raised",
        DATA,
        timeout_s=TIMEOUT_S,
        allowed_hosts={"127.0.0.1"},
    )
    assert attempt.outcome is DeliveryOutcome.RETRY and attempt.status_code is None
    assert attempt.error


def test_caller_mistakes_raise(receiver: Receiver, secret: str) -> None:
    with pytest.raises(ValueError):
        deliver(receiver.url("/ok"), [secret], "m1", "alarm.exploded", DATA, timeout_s=0.3,
                allowed_hosts={"127.0.0.1"})  # fmt: skip
    with pytest.raises(ValueError):
        deliver(receiver.url("/ok"), [], "m1", "alarm.raised", DATA, timeout_s=0.3,
                allowed_hosts={"127.0.0.1"})  # fmt: skip
    with pytest.raises(ValueError):
        send(receiver, "/ok", secret, now=datetime(2026, 1, 1))
    with pytest.raises(ValueError):
        deliver(receiver.url("/ok"), [secret], "m1", "alarm.raised", {"x": float("nan")},
                timeout_s=0.3, allowed_hosts={"127.0.0.1"})  # fmt: skip
    assert receiver.received == []


def _ipv6_loopback_available() -> bool:
    try:
        with socket.socket(socket.AF_INET6) as s:
            s.bind(("::1", 0))
        return True
    except OSError:
        return False


@pytest.mark.skipif(not _ipv6_loopback_available(), reason="no IPv6 loopback here")
def test_ipv6_loopback_needs_the_allow_list_too(secret: str) -> None:
    with Receiver("::1") as r6:
        kwargs = {"timeout_s": PROMPT_S}
        refused = deliver(r6.url("/ok"), [secret], "m6", "alarm.raised", DATA,
                          allowed_hosts={"127.0.0.1"}, **kwargs)  # fmt: skip
        assert refused.outcome is DeliveryOutcome.REJECTED
        ok = deliver(r6.url("/ok"), [secret], "m6", "alarm.raised", DATA,
                     allowed_hosts={"::1"}, **kwargs)  # fmt: skip
        assert ok.outcome is DeliveryOutcome.DELIVERED and ok.connected_address == "::1"
        (got,) = r6.received
        assert got.headers["host"] == f"[::1]:{r6.port}"


# --- TLS: the connection goes to the pinned address, the certificate is checked against the
# URL's host name, and that name is sent as SNI.


@pytest.fixture(scope="module")
def certificate(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if shutil.which("openssl") is None:
        pytest.skip("openssl is needed to make a test certificate")
    folder = tmp_path_factory.mktemp("tls")
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
         "-nodes", "-days", "1", "-subj", "/CN=control-room.test",
         "-addext", "subjectAltName=DNS:control-room.test",
         "-keyout", str(folder / "key.pem"), "-out", str(folder / "cert.pem")],
        check=True, capture_output=True, timeout=30,
    )  # fmt: skip
    return folder


@pytest.fixture
def tls_receiver(certificate: Path) -> Iterator[Receiver]:
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    context.load_cert_chain(certificate / "cert.pem", certificate / "key.pem")

    def remember_name(sock: ssl.SSLObject, name: str | None, _ctx: ssl.SSLContext) -> None:
        sock.server_name_seen = name  # type: ignore[attr-defined]

    context.sni_callback = remember_name  # type: ignore[assignment]
    with Receiver(tls=context) as r:
        yield r


def test_https_keeps_the_host_name_for_sni_and_the_certificate(
    tls_receiver: Receiver, certificate: Path, secret: str
) -> None:
    trust = ssl.create_default_context(cafile=str(certificate / "cert.pem"))
    attempt = deliver(
        tls_receiver.url("/ok", host="control-room.test"),
        [secret],
        new_message_id(),
        "alarm.raised",
        DATA,
        timeout_s=2.0,  # a TLS handshake on a busy 2-core machine
        allowed_hosts={"control-room.test"},
        resolve=loopback_resolver,
        tls_verify=trust,
    )
    assert attempt.outcome is DeliveryOutcome.DELIVERED, attempt.error
    (got,) = tls_receiver.received
    assert got.server_name == "control-room.test"
    assert got.headers["host"] == f"control-room.test:{tls_receiver.port}"
    verify(got.headers, got.body, secret)

    # A name the certificate does not carry fails, though it resolves to the same address.
    wrong = deliver(
        tls_receiver.url("/ok", host="other.test"),
        [secret],
        new_message_id(),
        "alarm.raised",
        DATA,
        timeout_s=2.0,
        allowed_hosts={"other.test"},
        resolve=loopback_resolver,
        tls_verify=trust,
    )
    assert wrong.outcome is DeliveryOutcome.RETRY and wrong.status_code is None
    assert "certificate" in (wrong.error or "").lower()
    assert len(tls_receiver.received) == 1
