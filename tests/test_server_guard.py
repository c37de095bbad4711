"""What every request passes before a route (server/guard.py) and the connection limits (server/serving.py), over
real HTTP on loopback: the API key, request ids, the body limit and body timeout, the header timeout, the
connection cap. One server of the Random planner for the module, so these run in a few seconds (mutation testing
runs them once per mutant)."""

import socket
import time

import httpx
import pytest

from apivot_client.models import ErrorBody
from server.config import ServerConfig

from test_server_common import RANDOM_CHECKPOINT, plan_body, serve

KEY = "s3cret-K3y_~+/="
AUTH = {"Authorization": f"Bearer {KEY}"}
MAX_BODY = 50_000
TIMEOUT_S = 1.0


@pytest.fixture(scope="module")
def server():
    with serve(RANDOM_CHECKPOINT, api_key=KEY, max_body_bytes=MAX_BODY, header_timeout_s=TIMEOUT_S,
               body_timeout_s=TIMEOUT_S, max_connections=64) as server:
        yield server


@pytest.fixture(scope="module")
def url(server):
    return server.url


def address(url: str) -> tuple[str, int]:
    host, port = url.removeprefix("http://").split(":")
    return host, int(port)


def error_of(response: httpx.Response) -> str:
    return ErrorBody.model_validate(response.json()).error.code


def read_all(conn: socket.socket, limit_s: float) -> tuple[bytes, float]:
    """Everything the server sends until it closes the connection, and when it closed it (seconds)."""
    conn.settimeout(limit_s)
    started = time.monotonic()
    received = b""
    while chunk := conn.recv(65536):
        received += chunk
    return received, time.monotonic() - started


def metric(url: str, prefix: str) -> float:
    for line in httpx.get(url + "/metrics", headers=AUTH).text.splitlines():
        if line.startswith(prefix):
            return float(line.rsplit(" ", 1)[1])
    return 0.0


# -- the API key ------------------------------------------------------------------------------------------------


def test_the_guard_applies_every_setting_it_was_given(url):
    """First in the module on purpose: mutation testing maps the Guard's construction (at the fixture's set-up) to
    the first test only, so this one checks each setting."""
    assert httpx.post(url + "/plan", json=plan_body()).status_code == 401  # api_key
    assert httpx.post(url + "/plan", json=plan_body(), headers=AUTH).status_code == 200
    assert httpx.post(url + "/plan", content=_padded(MAX_BODY + 1),  # max_body_bytes
                      headers={**AUTH, "Content-Type": "application/json"}).status_code == 413
    assert httpx.post(url + "/plan", content=_padded(MAX_BODY),
                      headers={**AUTH, "Content-Type": "application/json"}).status_code == 200
    label = 'apivot_requests_total{planner="",route="/health",status="200"}'  # on_response
    before = metric(url, label)
    httpx.get(url + "/health")
    assert metric(url, label) == before + 1



@pytest.mark.parametrize(
    "authorization",
    [f"Bearer {KEY}", f"bearer {KEY}", f"BEARER {KEY}", f"Bearer  {KEY}", f"Bearer \t{KEY}"],
    ids=["canonical", "lowercase-scheme", "uppercase-scheme", "two-spaces", "space-and-tab"],
)
def test_the_key_is_accepted_as_a_bearer_token(url, authorization):
    assert httpx.post(url + "/plan", json=plan_body(), headers={"Authorization": authorization}).status_code == 200


@pytest.mark.parametrize(
    "headers, message",
    [
        ({}, "missing bearer token"),
        ({"Authorization": KEY}, "missing bearer token"),
        ({"Authorization": "Bearer"}, "missing bearer token"),
        ({"Authorization": f"Basic {KEY}"}, "missing bearer token"),
        ({"Authorization": f"Token {KEY}"}, "missing bearer token"),
        ({"Authorization": "Bearer wrong"}, "wrong API key"),
        ({"Authorization": f"Bearer {KEY}x"}, "wrong API key"),
        ({"Authorization": f"Bearer {KEY[:-1]}"}, "wrong API key"),
        ({"Authorization": f"Bearer {KEY.upper()}"}, "wrong API key"),
    ],
    ids=["none", "no-scheme", "scheme-only", "basic", "token-scheme", "wrong", "longer", "shorter",
         "other-case"],
)
def test_a_missing_or_wrong_key_is_a_401(url, headers, message):
    response = httpx.post(url + "/plan", json=plan_body(), headers=headers)
    assert response.status_code == 401 and error_of(response) == "unauthorized"
    assert message in response.json()["error"]["message"]
    assert response.headers["www-authenticate"] == "Bearer"
    assert response.headers["content-type"] == "application/json"


def test_only_health_is_open(url):
    assert httpx.get(url + "/health").json() == {"status": "ok"}
    assert httpx.get(url + "/health/").status_code == 401  # the open path is exact
    assert httpx.get(url + "/ready").status_code == 401


def test_refusals_are_counted_by_route_and_status(url):
    label = 'apivot_requests_total{planner="",route="/plan",status="401"}'
    before = metric(url, label)
    httpx.post(url + "/plan", json=plan_body())
    assert metric(url, label) == before + 1


# -- request ids ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("given", ["a", "ep-7:step.3_x", "x" * 128])
def test_a_valid_request_id_is_echoed(url, given):
    response = httpx.get(url + "/health", headers={"X-Request-Id": given})
    assert response.headers["x-request-id"] == given


@pytest.mark.parametrize("given", ["", "x" * 129, "a b", "a/b", "ünï"], ids=["empty", "129-chars", "space", "slash",
                                                                             "non-ascii"])
def test_an_invalid_request_id_is_replaced(url, given):
    headers = {"X-Request-Id": given.encode()} if given else {"X-Request-Id": ""}
    response = httpx.get(url + "/health", headers=headers)
    replaced = response.headers["x-request-id"]
    assert replaced != given and len(replaced) == 32 and int(replaced, 16) >= 0


def test_an_error_answer_carries_the_request_id_too(url):
    response = httpx.post(url + "/plan", json=plan_body(), headers={"X-Request-Id": "refused-1"})
    assert response.status_code == 401 and response.headers["x-request-id"] == "refused-1"


# -- the body ---------------------------------------------------------------------------------------------------


def _padded(size: int) -> bytes:
    body = httpx.Request("POST", "http://x", json=plan_body()).content
    return body + b" " * (size - len(body))


def test_a_declared_length_over_the_limit_is_refused_before_the_key_is_even_needed(url):
    host, port = address(url)
    with socket.create_connection((host, port), timeout=10) as conn:
        conn.sendall(f"POST /plan HTTP/1.1\r\nHost: {host}\r\nAuthorization: Bearer {KEY}\r\nContent-Type: "
                     f"application/json\r\nContent-Length: {MAX_BODY + 1}\r\n\r\n".encode())
        received, _ = read_all(conn, 10)
    head, _, body = received.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 413 ") and b"connection: close" in head.lower()
    assert ErrorBody.model_validate_json(body).error.code == "body_too_large"


def test_a_body_of_exactly_the_limit_passes_and_one_byte_more_does_not(url):
    headers = {**AUTH, "Content-Type": "application/json"}
    assert httpx.post(url + "/plan", content=_padded(MAX_BODY), headers=headers).status_code == 200
    too_large = httpx.post(url + "/plan", content=_padded(MAX_BODY + 1), headers=headers)
    assert too_large.status_code == 413 and error_of(too_large) == "body_too_large"
    streamed = httpx.post(url + "/plan", content=iter([_padded(MAX_BODY), b" "]), headers=headers)
    assert streamed.status_code == 413 and error_of(streamed) == "body_too_large"
    streamed_at_limit = httpx.post(url + "/plan", content=iter([_padded(MAX_BODY - 1), b" "]), headers=headers)
    assert streamed_at_limit.status_code == 200


def test_a_body_that_stops_arriving_is_a_408_at_the_body_timeout(url):
    host, port = address(url)
    with socket.create_connection((host, port), timeout=10) as conn:
        conn.sendall(f"POST /plan HTTP/1.1\r\nHost: {host}\r\nAuthorization: Bearer {KEY}\r\nContent-Type: "
                     "application/json\r\nContent-Length: 1000\r\n\r\n{\"goal\": ".encode())
        received, seconds = read_all(conn, 10)
    head, _, body = received.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 408 "), received
    assert ErrorBody.model_validate_json(body).error.code == "body_timeout"
    assert TIMEOUT_S * 0.9 <= seconds < TIMEOUT_S + 2


def test_a_slow_but_steady_body_is_still_cut_at_the_timeout(url):
    host, port = address(url)
    with socket.create_connection((host, port), timeout=10) as conn:
        conn.sendall(f"POST /plan HTTP/1.1\r\nHost: {host}\r\nAuthorization: Bearer {KEY}\r\nContent-Type: "
                     "application/json\r\nContent-Length: 100\r\n\r\n".encode())
        started = time.monotonic()
        try:
            for _ in range(20):  # one byte every 0.2 s: a 100-byte body would take 20 s
                conn.sendall(b" ")
                time.sleep(0.2)
        except OSError:
            pass  # the server has answered and closed
        received, _ = read_all(conn, 10)
    assert received.startswith(b"HTTP/1.1 408 ") and time.monotonic() - started < TIMEOUT_S + 3


# -- headers and connections ------------------------------------------------------------------------------------


def test_a_connection_that_sends_nothing_is_closed_at_the_header_timeout(url):
    with socket.create_connection(address(url), timeout=10) as conn:
        received, seconds = read_all(conn, 10)
    assert received.startswith(b"HTTP/1.1 408 ") and b"header_timeout" in received
    assert TIMEOUT_S * 0.9 <= seconds < TIMEOUT_S + 2


def test_headers_trickling_in_are_cut_at_the_header_timeout(url):
    host, port = address(url)
    with socket.create_connection((host, port), timeout=10) as conn:
        started = time.monotonic()
        conn.sendall(f"GET /health HTTP/1.1\r\nHost: {host}\r\n".encode())
        try:
            for _ in range(20):  # a header byte every 0.2 s resets no timer
                conn.sendall(b"X")
                time.sleep(0.2)
        except OSError:
            pass
        received, _ = read_all(conn, 10)
    head, _, body = received.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 408 ") and b"content-type: application/json" in head
    assert ErrorBody.model_validate_json(body).error.code == "header_timeout"
    assert time.monotonic() - started < TIMEOUT_S + 3


def test_a_kept_alive_connection_serves_requests_past_the_header_timeout(url):
    with httpx.Client(base_url=url, headers=AUTH) as client:
        assert client.get("/health").status_code == 200
        time.sleep(TIMEOUT_S * 0.6)
        assert client.post("/plan", json=plan_body()).status_code == 200
        time.sleep(TIMEOUT_S * 0.6)  # 1.2 timeouts since the connection opened: only each request's headers count
        assert client.get("/health").status_code == 200


def test_beyond_the_connection_cap_uvicorn_answers_503():
    with serve(RANDOM_CHECKPOINT, max_connections=3) as capped:
        host, port = address(capped.url)
        held = [socket.create_connection((host, port), timeout=10) for _ in range(3)]
        try:
            time.sleep(0.2)
            refused = httpx.get(capped.url + "/health")
            assert refused.status_code == 503
        finally:
            for conn in held:
                conn.close()
        time.sleep(0.2)
        assert httpx.get(capped.url + "/health").status_code == 200


@pytest.mark.parametrize(
    "key, problem",
    [(" secret-key ", "whitespace"), ("secret-key\n", "whitespace"), ("secret-kéy", "not ASCII"),
     ("secret\x00key", "a control character"), ("secret key", "whitespace"), ("   ", "must not be empty"),
     ("", "must not be empty")],
    ids=["padded", "newline", "non-ascii", "nul", "inner-space", "blank", "empty"],
)
def test_a_key_no_client_could_send_is_refused_at_startup(key, problem):
    with pytest.raises(ValueError, match=problem) as refused:
        ServerConfig(api_key=key).validate()
    assert "secret" not in str(refused.value)  # the key itself is never echoed


def test_a_client_that_disconnects_is_noticed_while_its_call_runs(tiny_checkpoint):
    """``disconnected`` (the watcher every plan call runs) against a call long enough to outlive its client."""
    from test_server_limits import LONG, _start_and_abandon, wait_for_in_flight

    with serve(tiny_checkpoint) as model_server:
        planner = httpx.get(model_server.url + "/planners").json()["default"]
        conn = _start_and_abandon(model_server.url, plan_body(**LONG))
        wait_for_in_flight(model_server.url, planner, 1)
        conn.close()
        assert wait_for_in_flight(model_server.url, planner, 0, timeout_s=10) < 3.0
        assert httpx.get(model_server.url + "/health", timeout=5).status_code == 200  # the loop is not spinning
