"""The HTTP API against hostile input: garbage on the port, path traversal, oversize bodies,
TLS and the off-loopback refusals, and the API tokens (constant-time check, the file).

Everything runs against a real receiver on loopback, every socket with a timeout."""

from __future__ import annotations

import asyncio
import base64
import hashlib
import random
import socket
import ssl
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

import orjson
import pytest
import trustme

from cloud.api import MAX_BODY
from cloud.auth import ApiTokens, Caller, load_api_tokens
from cloud.commands import MAX_MODEL_BYTES
from cloud.receiver import Receiver, ReceiverConfig, ReceiverThread
from gateway.core.errors import ConfigError
from gateway.uplink import protocol as p
from tests.cloud.conftest import TOKEN
from tests.cloud.service import SESSION, VEHICLE, shipped_drive
from tests.cloud.test_receiver import Wire

pytestmark = pytest.mark.integration  # a real receiver on loopback sockets

SEGMENT = "seg-000001.mcap"
SECRET = b"TOP-SECRET-beside-the-data-dir-7f3a"
OPERATOR = "operator-token-hardening"
VIEWER = "viewer-token-hardening"
API_TOKENS = ApiTokens(((OPERATOR.encode(), Caller("chief", "operator")),
                        (VIEWER.encode(), Caller("pits", "viewer"))))
TIMEOUT_S = 5.0


@dataclass
class Served:
    """A receiver on a shipped drive, with secrets placed around its data directory."""

    rt: ReceiverThread
    tmp: Path

    @property
    def http_port(self) -> int:
        assert self.rt.receiver is not None and self.rt.receiver.http_port
        return self.rt.receiver.http_port

    @property
    def data_dir(self) -> Path:
        return self.tmp / "cloud"


def plant_secrets(tmp: Path) -> list[Path]:
    """Files outside the data dir, each where a traversal from a segment path would land,
    and named like segments so only the path checks stand in the way."""
    spots = [tmp / SEGMENT, tmp / SESSION / SEGMENT, tmp / "outside" / SEGMENT,
             tmp / "outside" / SESSION / SEGMENT, tmp / "secret.txt"]
    for f in spots:
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_bytes(SECRET)
    return spots


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    tmp = tmp_path_factory.mktemp("api-hardening")
    shipped_drive(tmp, 10.0)
    plant_secrets(tmp)
    rt = ReceiverThread(ReceiverConfig(
        tmp / "cloud", tokens={VEHICLE: TOKEN}, http_host="127.0.0.1", http_rate=1e6,
        api_tokens=API_TOKENS, handshake_timeout_s=2.0, heartbeat_s=1.0)).start()
    try:
        yield Served(rt, tmp)
    finally:
        # a request whose declared body never came is answered (413) at once, but aiohttp
        # then lingers up to 10 s for that body; stopping the loop under it would leave a
        # pending task behind, so let it end first (bounded)
        end = time.monotonic() + 12
        while rt.call(_request_handlers, rt.loop) and time.monotonic() < end:
            time.sleep(0.2)
        rt.stop()


def _request_handlers(loop: asyncio.AbstractEventLoop) -> int:
    return sum(1 for t in asyncio.all_tasks(loop) if "RequestHandler.start" in repr(t))


# -- a raw HTTP client: exactly these bytes, whatever comes back ---------------------------

@dataclass
class Answer:
    """What the server did: a status (and its body), or closed without an answer."""

    status: int | None
    headers: dict[str, str]
    body: bytes
    raw: bytes


def parse(raw: bytes) -> Answer:
    if not raw.startswith(b"HTTP/"):
        assert not raw, f"not an HTTP answer: {raw[:200]!r}"
        return Answer(None, {}, b"", raw)
    head, _, body = raw.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split()[1])
    headers = {k.strip().lower(): v.strip() for k, _, v in
               (line.partition(":") for line in lines[1:])}
    return Answer(status, headers, body, raw)


def exchange(port: int, data: bytes, *, shut: bool = False,
             timeout_s: float = TIMEOUT_S) -> Answer:
    """Send ``data``; read until the server closes, or until one whole answer arrived.
    Neither within the timeout fails the test: a hung connection is not an answer."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout_s) as s:
        try:
            s.sendall(data)
            if shut:
                s.shutdown(socket.SHUT_WR)
        except (BrokenPipeError, ConnectionResetError):
            pass  # it closed on us while we were still sending: fine, see what it said
        raw = b""
        while True:
            try:
                chunk = s.recv(65536)
            except ConnectionResetError:
                break
            except TimeoutError:
                raise AssertionError(f"no answer and not closed after {timeout_s} s "
                                     f"(got {raw[:200]!r})") from None
            if not chunk:
                break
            raw += chunk
            if whole(raw):
                break
    return parse(raw)


def whole(raw: bytes) -> bool:
    """One complete answer with a Content-Length body."""
    head, sep, body = raw.partition(b"\r\n\r\n")
    if not sep:
        return False
    for line in head.split(b"\r\n")[1:]:
        name, _, value = line.partition(b":")
        if name.strip().lower() == b"content-length":
            return len(body) >= int(value)
    return False


def request(method: str, target: bytes | str, headers: dict[str, str] | None = None,
            body: bytes = b"") -> bytes:
    """A request's bytes, the target sent as given (no normalisation, no quoting)."""
    t = target.encode("latin-1") if isinstance(target, str) else target
    h = {"Host": "127.0.0.1", "Authorization": f"Bearer {OPERATOR}", "Connection": "close",
         **(headers or {})}
    if body and "Transfer-Encoding" not in h:
        h.setdefault("Content-Length", str(len(body)))
    lines = b"".join(f"{k}: {v}\r\n".encode("latin-1") for k, v in h.items())
    return method.encode() + b" " + t + b" HTTP/1.1\r\n" + lines + b"\r\n" + body


def assert_alive(served: Served) -> None:
    """The receiver survived: the API answers and the uplink takes a car's HELLO."""
    r = exchange(served.http_port, request("GET", "/api/v1/health"))
    assert r.status == 200, r.raw[:300]
    assert "online" in orjson.loads(r.body)
    w = Wire(served.rt.port)
    try:
        assert isinstance(w.hello(), p.Welcome)
    finally:
        w.close()


# -- garbage on the HTTP port ------------------------------------------------------------

GARBAGE: dict[str, tuple[bytes, bool]] = {  # name -> (bytes, half-close after sending)
    "random_bytes": (random.Random(7).randbytes(8192), False),
    "random_bytes_then_eof": (random.Random(8).randbytes(300), True),
    "truncated_request_line": (b"GET /api/v1/heal", True),
    "truncated_headers": (b"GET /api/v1/health HTTP/1.1\r\nHost: 127.0.0.1\r\nX-A", True),
    "header_line_100k": (b"GET /api/v1/health HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Big: "
                         + b"a" * 100_000 + b"\r\n\r\n", False),
    "request_line_100k": (b"GET /" + b"a" * 100_000 + b" HTTP/1.1\r\n\r\n", False),
    "too_many_headers": (b"GET /api/v1/health HTTP/1.1\r\n"
                         + b"".join(b"X-%d: 1\r\n" % i for i in range(1000)) + b"\r\n", False),
    "unknown_method": (b"FROB /api/v1/health HTTP/1.1\r\nHost: 127.0.0.1\r\n"
                       b"Connection: close\r\n\r\n", False),
    "bad_method_bytes": (b"G\x00T\x7f /api/v1/health HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n",
                         False),
    "http_0_9_then_eof": (b"GET /api/v1/health\r\n", True),
    "bad_version": (b"GET /api/v1/health HTTP/7.3\r\nHost: 127.0.0.1\r\n\r\n", False),
    "nul_in_target": (b"GET /api/v1/vehicles/car1\x00/latest HTTP/1.1\r\n"
                      b"Host: 127.0.0.1\r\n\r\n", False),
    "content_length_999999999_no_body": (request(
        "POST", f"/api/v1/vehicles/{VEHICLE}/commands",
        {"Content-Type": "application/json", "Content-Length": "999999999"}), False),
    "content_length_not_a_number": (request(
        "POST", f"/api/v1/vehicles/{VEHICLE}/commands",
        {"Content-Type": "application/json", "Content-Length": "12abc"}), False),
    "chunked_garbage": (request(
        "POST", f"/api/v1/vehicles/{VEHICLE}/commands",
        {"Content-Type": "application/json", "Transfer-Encoding": "chunked"},
        b"zz\r\nnot hex\r\n"), False),
}


@pytest.mark.parametrize("name", list(GARBAGE))
def test_garbage_on_the_http_port_is_refused_and_the_receiver_survives(served, name):
    data, shut = GARBAGE[name]
    answer = exchange(served.http_port, data, shut=shut)
    assert answer.status is None or 400 <= answer.status < 500, answer.raw[:300]
    if name == "content_length_999999999_no_body":
        assert answer.status == 413  # at once, not after waiting for the body
        assert "error" in orjson.loads(answer.body)  # ours, as JSON
    assert_alive(served)


def test_an_http_0_9_line_is_answered_or_closed_without_eof(served):
    # aiohttp waits for the rest of the request; the receiver's keepalive_timeout (5 s)
    # closes it rather than aiohttp's default hour
    exchange(served.http_port, b"GET /api/v1/health\r\n", timeout_s=8.0)
    assert_alive(served)


def test_many_garbage_connections_at_once(served):
    """Thirty garbage connections held open together do not stop the API or the cars."""
    socks = []
    try:
        for i in range(30):
            s = socket.create_connection(("127.0.0.1", served.http_port), timeout=TIMEOUT_S)
            s.sendall(random.Random(i).randbytes(100) if i % 2 else b"GET /api/v1/he")
            socks.append(s)
        assert_alive(served)
    finally:
        for s in socks:
            s.close()
    assert_alive(served)


# -- traversal -----------------------------------------------------------------------------

def _abs(path: Path) -> str:
    return quote(str(path), safe="")


S, G = SESSION, SEGMENT
TRAVERSALS = [  # (id, session, segment), each sent exactly as written
    # {session}
    (VEHICLE, "..%2F..%2Foutside", G),
    (VEHICLE, f"..%2F..%2F..%2F{S}", G),
    (VEHICLE, "%2E%2E", G),
    (VEHICLE, "..", G),
    (VEHICLE, "%2e%2e%2f%2e%2e%2f%2e%2e", G),
    (VEHICLE, "%252E%252E%252F%252E%252E%252F%252E%252E", G),
    (VEHICLE, f"..%252F..%252F..%252F{S}", G),
    (VEHICLE, "..%5C..%5Coutside", G),
    (VEHICLE, "..\\..\\outside", G),
    (VEHICLE, f"{S}%00", G),
    (VEHICLE, "%00", G),
    (VEHICLE, "%2Fetc", "passwd"),
    (VEHICLE, "%2Fetc%2Fpasswd", G),
    (VEHICLE, f"a..%2F..%2F..%2F..%2F{S}", G),
    # {segment}
    (VEHICLE, S, f"..%2F..%2F..%2F{G}"),
    (VEHICLE, S, f"..%252F..%252F..%252F{G}"),
    (VEHICLE, S, f"%2E%2E%2F%2E%2E%2F%2E%2E%2F{G}"),
    (VEHICLE, S, "%2E%2E%2F%2E%2E%2F%2E%2E%2Fsecret.txt"),
    (VEHICLE, S, f"..%5C..%5C..%5C{G}"),
    (VEHICLE, S, f"..\\..\\..\\{G}"),
    (VEHICLE, S, f"{G}%00"),
    (VEHICLE, S, f"{G}%00.txt"),
    (VEHICLE, S, "seg-000001%00.mcap"),
    (VEHICLE, S, "%2Fetc%2Fpasswd"),
    (VEHICLE, S, "%252Fetc%252Fpasswd"),
    (VEHICLE, S, f"{G}%2F..%2F..%2F..%2F{G}"),
    (VEHICLE, S, "..%2F..%2F.catalog.sqlite3"),
    # {id}
    ("..%2F..%2Foutside", S, G),
    ("..%2Foutside", S, G),
    ("..", S, G),
    ("%2E%2E", S, G),
    ("%252E%252E%252Foutside", S, G),
    ("..%5Coutside", S, G),
    ("..\\outside", S, G),
    (f"{VEHICLE}%00", S, G),
    ("%00", S, G),
    ("%2Fetc", S, G),
    (f"{VEHICLE}%2F..%2F..%2Foutside", S, G),
]
DOTTED = [  # literal dot segments, left for the server to make sense of
    f"/api/v1/vehicles/{VEHICLE}/segments/../../../outside/{S}/{G}",
    f"/api/v1/vehicles/{VEHICLE}/segments/{S}/../../../../outside/{G}",
    f"/api/v1/vehicles/{VEHICLE}/segments/{S}/./../../../../{G}",
]


def segment_url(vehicle: str, session: str, segment: str) -> str:
    return f"/api/v1/vehicles/{vehicle}/segments/{session}/{segment}"


def refused(answer: Answer) -> None:
    """A 400/404 JSON error, and nothing of a file outside the data directory."""
    assert answer.status in (400, 404), answer.raw[:300]
    assert answer.headers["content-type"].startswith("application/json")
    assert "error" in orjson.loads(answer.body)
    assert SECRET not in answer.raw and b"root:" not in answer.raw
    assert b"SQLite format" not in answer.raw


@pytest.mark.parametrize("parts", TRAVERSALS, ids=["/".join(t) for t in TRAVERSALS])
def test_traversal_in_segment_paths_is_404_json_and_never_a_file_outside(served, parts):
    answer = exchange(served.http_port, request("GET", segment_url(*parts)))
    refused(answer)
    # the route matched and its own checks refused it (not the router's 404)
    assert "no such" in orjson.loads(answer.body)["error"], answer.body


@pytest.mark.parametrize("target", DOTTED)
def test_literal_dot_segments_never_leave_the_data_dir(served, target):
    refused(exchange(served.http_port, request("GET", target)))


def test_absolute_paths_to_the_secrets_are_404(served):
    for secret in plant_secrets(served.tmp):
        for parts in ((VEHICLE, _abs(secret.parent), secret.name),
                      (_abs(secret.parent.parent), secret.parent.name, secret.name),
                      (VEHICLE, S, _abs(secret)),
                      (_abs(secret.parent), S, G)):
            refused(exchange(served.http_port, request("GET", segment_url(*parts))))


def test_the_real_segment_still_downloads(served):
    """The same route serves the real segment (so the refusals above are not blanket)."""
    answer = exchange(served.http_port, request("GET", segment_url(VEHICLE, S, G)),
                      timeout_s=10)
    seg = served.data_dir / VEHICLE / SESSION / SEGMENT
    assert answer.status == 200 and answer.body == seg.read_bytes()


# -- body sizes ----------------------------------------------------------------------------

def post(served: Served, body: bytes, token: str = OPERATOR,
         headers: dict[str, str] | None = None) -> Answer:
    return exchange(served.http_port, request(
        "POST", f"/api/v1/vehicles/{VEHICLE}/commands",
        {"Content-Type": "application/json", "Authorization": f"Bearer {token}",
         **(headers or {})}, body), timeout_s=10)


def test_a_body_over_1_mib_is_413_json(served):
    for body in (b"x" * (MAX_BODY + 1), b"{" + b" " * (3 * MAX_BODY) + b"}",
                 orjson.dumps({"kind": "show_prompt", "args": {"text": "y" * MAX_BODY}})):
        answer = post(served, body)
        assert answer.status == 413, answer.raw[:300]
        assert answer.headers["content-type"].startswith("application/json")
        assert "error" in orjson.loads(answer.body)
    # streamed (chunked, no length declared): refused once over the limit
    chunk = b"x" * 65536
    body = b"".join(b"%x\r\n%s\r\n" % (len(chunk), chunk) for _ in range(20)) + b"0\r\n\r\n"
    answer = post(served, body, headers={"Transfer-Encoding": "chunked"})
    assert answer.status == 413, answer.raw[:300]
    assert "error" in orjson.loads(answer.body)
    assert_alive(served)


def test_a_twin_model_command_near_800_kb_is_accepted_from_operators_only(served, tmp_path):
    model = tmp_path / "model.bin"
    model.write_bytes(random.Random(3).randbytes(MAX_MODEL_BYTES))
    data = model.read_bytes()
    args = {"model_b64": base64.b64encode(data).decode("ascii"),
            "sha256": hashlib.sha256(data).hexdigest(), "name": model.name,
            "bytes": len(data)}
    body = orjson.dumps({"kind": "twin-model", "args": args, "expires_s": 600})
    assert 780_000 < len(body) < MAX_BODY
    viewer = post(served, body, VIEWER)
    assert viewer.status == 403 and "viewer" in orjson.loads(viewer.body)["error"]
    answer = post(served, body)
    assert answer.status == 202, answer.raw[:300]
    queued = orjson.loads(answer.body)
    assert queued["state"] == "queued"
    rx = served.rt.receiver
    assert rx is not None
    (cmd,) = [c for c in served.rt.call(rx.catalog.pending_commands, VEHICLE)
              if c.id == queued["id"]]
    assert cmd.kind == "twin-model" and cmd.args == args


# -- TLS, and the refusals off loopback ----------------------------------------------------

@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> tuple[trustme.CA, Path, Path]:
    d = tmp_path_factory.mktemp("certs")
    ca = trustme.CA()
    server = ca.issue_cert("127.0.0.1", "localhost")
    cert, key = d / "server.pem", d / "server.key"
    server.private_key_and_cert_chain_pem.write_to_path(str(cert))
    server.private_key_pem.write_to_path(str(key))
    return ca, cert, key


def test_tls_on_the_http_port(tmp_path, certs):
    ca, cert, key = certs
    rt = ReceiverThread(ReceiverConfig(tmp_path / "cloud", http_host="127.0.0.1",
                                       tls_cert=cert, tls_key=key,
                                       handshake_timeout_s=2.0)).start()
    try:
        assert rt.receiver is not None
        port = rt.receiver.http_port
        trusting = ssl.create_default_context()
        ca.configure_trust(trusting)
        with urllib.request.urlopen(f"https://127.0.0.1:{port}/api/v1/health",
                                    context=trusting, timeout=TIMEOUT_S) as r:
            assert r.status == 200 and "online" in orjson.loads(r.read())
        # a client that does not trust the CA refuses the server
        with pytest.raises(urllib.error.URLError, match="CERTIFICATE_VERIFY_FAILED"):
            urllib.request.urlopen(f"https://127.0.0.1:{port}/api/v1/health",
                                   context=ssl.create_default_context(), timeout=TIMEOUT_S)
        # plaintext to the TLS port: no HTTP answer, the connection fails or closes
        with pytest.raises((urllib.error.URLError, ConnectionError, OSError)):
            urllib.request.urlopen(f"http://127.0.0.1:{port}/api/v1/health",
                                   timeout=TIMEOUT_S)
        answer = exchange(port, request("GET", "/api/v1/health"))
        assert answer.status is None
        # and TLS still works after that
        with urllib.request.urlopen(f"https://localhost:{port}/api/v1/vehicles",
                                    context=trusting, timeout=TIMEOUT_S) as r:
            assert r.status == 200
    finally:
        rt.stop()


def test_off_loopback_needs_api_tokens_then_tls(tmp_path, certs):
    _, cert, key = certs
    data = tmp_path / "cloud"
    with pytest.raises(ConfigError, match="--api-tokens"):
        Receiver(ReceiverConfig(data, http_host="0.0.0.0"))
    with pytest.raises(ConfigError, match=r"(?i)\btls\b"):
        Receiver(ReceiverConfig(data, http_host="0.0.0.0", api_tokens=API_TOKENS))
    with pytest.raises(ConfigError, match="--api-tokens"):  # TLS alone is not enough
        Receiver(ReceiverConfig(data, http_host="0.0.0.0", tls_cert=cert, tls_key=key))
    assert not data.exists()  # refused before touching any state, nothing listens


# -- tokens --------------------------------------------------------------------------------

def test_token_check_finds_each_caller_and_nothing_else():
    tokens = ApiTokens(((b"viewer-token-1", Caller("pits", "viewer")),
                        (b"operator-token-1", Caller("chief", "operator")),
                        (b"\xc3\xa9t\xc3\xa9-token-\xe2\x82\xac", Caller("ete", "viewer"))))
    assert tokens.caller("viewer-token-1") == Caller("pits", "viewer")
    assert tokens.caller("operator-token-1") == Caller("chief", "operator")
    assert tokens.caller("été-token-€") == Caller("ete", "viewer")
    for wrong in ("", "v", "viewer-token-", "viewer-token-1 ", "viewer-token-11",
                  "operator-token-1" + "x" * 1000, "VIEWER-TOKEN-1", "viewer-token-2",
                  "viewér-token-1", "operator-token-\u00b9", "\udcff\udcfe",
                  "operator-token-1\x00", "ete-token-€", "été-token-"):
        assert tokens.caller(wrong) is None, wrong
    assert tokens.caller("operator-token-1"[:-1]) is None  # a prefix
    assert ApiTokens(()).caller("anything") is None


def test_token_check_compares_with_every_token():
    """No early exit: a match on the first token still compares with the rest (the time
    says nothing about which one matched)."""
    import hmac
    from unittest import mock

    tokens = ApiTokens(tuple((f"token-number-{i}".encode(), Caller(f"c{i}", "viewer"))
                             for i in range(5)))
    with mock.patch("cloud.auth.hmac.compare_digest", wraps=hmac.compare_digest) as cmp:
        assert tokens.caller("token-number-0") == Caller("c0", "viewer")
        assert cmp.call_count == 5
        cmp.reset_mock()
        assert tokens.caller("nope") is None
        assert cmp.call_count == 5


def test_load_api_tokens_good_file(tmp_path):
    f = tmp_path / "api.toml"
    f.write_text('[viewers]\npits = "viewer-token-1"\n\n[operators]\n'
                 'chief = "operator-token-1"\n"race engineer" = "operator-token-2"\n',
                 encoding="utf-8")
    tokens = load_api_tokens(f)
    assert tokens.caller("viewer-token-1") == Caller("pits", "viewer")
    assert tokens.caller("operator-token-1") == Caller("chief", "operator")
    assert tokens.caller("operator-token-2") == Caller("race engineer", "operator")
    assert tokens.caller("viewer-token-1").may_command is False
    f.write_text('[operators]\nchief = "operator-token-1"\n', encoding="utf-8")
    assert load_api_tokens(f).caller("operator-token-1") == Caller("chief", "operator")


@pytest.mark.parametrize(("text", "key", "word"), [
    ('[viewers]\npits = "short"\n', "viewers.pits", "at least"),
    ('[viewers]\npits = ""\n', "viewers.pits", "at least"),
    ('[viewers]\npits = "same-token-1"\n[operators]\nchief = "same-token-1"\n',
     "operators.chief", "twice"),
    ('[viewers]\na = "same-token-1"\nb = "same-token-1"\n', "viewers.b", "twice"),
    ('[admins]\nroot = "admin-token-1"\n', "admins", "unknown table"),
    ('[viewers]\npits = "viewer-token-1"\n[extra]\nx = 1\n', "extra", "unknown table"),
    ('[viewers]\npits = 12345678\n', "viewers.pits", "string"),
    ('[operators]\nchief = ["operator-token-1"]\n', "operators.chief", "string"),
    ('[operators]\nchief = {token = "operator-token-1"}\n', "operators.chief", "string"),
    ('viewers = "viewer-token-1"\n', "viewers", "table"),
    ("", "", "no tokens"),
    ("[viewers]\n[operators]\n", "", "no tokens"),
    ('[viewers\npits = "x"\n', "", ""),  # not TOML
])
def test_load_api_tokens_bad_files_name_the_file_and_key(tmp_path, text, key, word):
    f = tmp_path / "api-tokens.toml"
    f.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError) as err:
        load_api_tokens(f)
    message = str(err.value)
    assert str(f) in message
    assert key in message and word in message, message


def test_load_api_tokens_missing_file(tmp_path):
    f = tmp_path / "nope.toml"
    with pytest.raises(ConfigError, match="cannot read") as err:
        load_api_tokens(f)
    assert str(f) in str(err.value)

