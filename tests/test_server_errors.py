"""A corpus of bad requests against the real server: every one gets its status and the contract's error body.

No input may produce a 500. The server here has small limits so that each limit can be hit inside the body limit.
"""

import base64
import io
import json
import socket
import struct
import zlib

import httpx
import numpy as np
import pytest
from PIL import Image

from apivot_client.models import ErrorBody

from fastapi import HTTPException

from server.background import BackgroundServer
from server.config import CheckpointSpec, ServerConfig
from server.errors import ERROR_CODES

from test_server_common import RANDOM_CHECKPOINT, plan_body, png_b64, png_bytes, wait_ready

MAX_BODY = 200_000
MAX_IMAGE_BYTES = 20_000
MAX_PIXELS = 100_000


def _raise(exc: Exception):
    async def route():
        raise exc

    return route


@pytest.fixture(scope="module")
def url():
    config = ServerConfig(checkpoints=[CheckpointSpec.parse(str(RANDOM_CHECKPOINT))], max_body_bytes=MAX_BODY,
                          max_image_bytes=MAX_IMAGE_BYTES, max_image_pixels=MAX_PIXELS)
    server = BackgroundServer(config)
    # Routes that fail the way only a bug (or a third-party component) can, to check the handlers' fallbacks.
    server.app.add_api_route("/test/bug", _raise(RuntimeError("boom")))
    server.app.add_api_route("/test/http-409", _raise(HTTPException(409, "conflict here")))
    server.app.add_api_route("/test/http-502", _raise(HTTPException(502, "bad gateway here", headers={"X-Up": "1"})))
    server.app.add_api_route("/test/http-400", _raise(HTTPException(400, "parse error")))
    server.app.add_api_route("/test/http-499", _raise(HTTPException(499, "client went away")))
    server.app.add_api_route("/test/http-500", _raise(HTTPException(500, "raised as a 500")))
    with server:
        wait_ready(server.url)
        yield server.url


def b64(raw: bytes) -> str:
    return base64.b64encode(raw).decode()


def encoded(image: Image.Image, fmt: str, **kwargs) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, format=fmt, **kwargs)
    return buffer.getvalue()


def png_header_only(width: int, height: int) -> bytes:
    """A PNG whose header claims width x height, with almost no pixel data (what a decompression bomb looks like)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(b"\0" * 16)) + chunk(b"IEND", b"")


def test_the_app_answers_every_failure_in_the_contracts_shape(url, caplog):
    """First in the module on purpose: mutation testing maps what runs while the app is built (the fixture's set-up:
    handlers installed, the schema's error responses) to the first test only, so this one checks them."""
    bug = httpx.get(url + "/test/bug")
    assert bug.status_code == 500 and bug.json()["error"]["code"] == "internal_error"
    assert "unhandled error on GET /test/bug" in caplog.text
    conflict = httpx.get(url + "/test/http-409")
    assert conflict.status_code == 409 and conflict.json()["error"] == {
        "code": "invalid_request", "message": "conflict here", "field": None}
    invalid = httpx.post(url + "/plan", json={"goal": "x"})  # a body the schema refuses: our handler, not FastAPI's
    assert invalid.status_code == 422 and invalid.json()["error"]["code"] == "missing_field"
    responses = httpx.get(url + "/openapi.json").json()["paths"]["/plan"]["post"]["responses"]
    assert responses["422"]["description"] == "error codes: " + ", ".join(ERROR_CODES[422])
    assert responses["500"]["content"]["application/json"]["schema"] == {"$ref": "#/components/schemas/ErrorBody"}


NOISE = np.random.default_rng(0).integers(0, 256, (100, 100, 3), dtype=np.uint8)
JSON = {"Content-Type": "application/json"}
OBJ = {"name": "bowl_1", "point": [1, 2]}

# (id, request kwargs for httpx, status, code, field)
CASES = [
    # the body is not JSON, or not a JSON object
    ("bad-json", dict(content=b"{", headers=JSON), 400, "invalid_json", None),
    ("truncated-json", dict(content=b'{"goal": "x", "image": ', headers=JSON), 400, "invalid_json", None),
    ("invalid-utf8", dict(content=b'{"goal": "\xff\xfe"}', headers=JSON), 400, "invalid_json", None),
    ("5000-digit-number", dict(content=b'{"seed": ' + b"9" * 5000 + b"}", headers=JSON), 400, "invalid_json", None),
    ("deeply-nested", dict(content=b"[" * 60_000 + b"]" * 60_000, headers=JSON), 400, "invalid_json", None),
    ("json-array", dict(content=b"[]", headers=JSON), 422, "invalid_request", None),
    ("json-null", dict(content=b"null", headers=JSON), 422, "invalid_request", None),
    ("json-string", dict(content=b'"plan"', headers=JSON), 422, "invalid_request", None),
    ("empty-body", dict(content=b"", headers=JSON), 422, "missing_field", None),
    ("no-content-type", dict(content=b'{"goal": "x"}'), 415, "unsupported_media_type", None),
    ("valid-body-no-content-type", dict(content=json.dumps(plan_body()).encode()), 415, "unsupported_media_type",
     None),
    ("valid-body-as-text-plain", dict(content=json.dumps(plan_body()).encode(), headers={"Content-Type": "text/plain"}),
     415, "unsupported_media_type", None),
    ("valid-body-json-lookalike", dict(content=json.dumps(plan_body()).encode(),
                                       headers={"Content-Type": "text/json+x"}), 415, "unsupported_media_type", None),
    ("text-plain", dict(content=b'{"goal": "x"}', headers={"Content-Type": "text/plain"}), 415,
     "unsupported_media_type", None),
    ("form", dict(data={"goal": "x"}), 415, "unsupported_media_type", None),
    # schema violations name the field
    ("missing-goal", dict(json={k: v for k, v in plan_body().items() if k != "goal"}), 422, "missing_field", "goal"),
    ("unknown-field", dict(json=plan_body(temprature=0.5)), 422, "unknown_field", "temprature"),
    ("unknown-nested-field", dict(json=plan_body(objects=[dict(OBJ, colour="red")])), 422, "unknown_field",
     "objects.0.colour"),
    ("goal-wrong-type", dict(json=plan_body(goal=12)), 422, "invalid_request", "goal"),
    ("goal-empty", dict(json=plan_body(goal="")), 422, "invalid_request", "goal"),
    ("goal-huge", dict(json=plan_body(goal="x" * 5000)), 422, "invalid_request", "goal"),
    ("image-wrong-type", dict(json=plan_body(image=[1, 2])), 422, "invalid_request", "image"),
    ("objects-not-a-list", dict(json=plan_body(objects="bowl_1")), 422, "invalid_request", "objects"),
    ("objects-empty", dict(json=plan_body(objects=[])), 422, "invalid_request", "objects"),
    ("objects-too-many", dict(json=plan_body(objects=[{"name": f"o_{i}", "point": [1, 1]} for i in range(300)])),
     422, "invalid_request", "objects"),
    ("object-name-with-space", dict(json=plan_body(objects=[{"name": "bowl 1", "point": [1, 2]}])), 422,
     "invalid_request", "objects.0.name"),
    ("object-names-repeat", dict(json=plan_body(objects=[OBJ, dict(OBJ, name="BOWL_1")])), 422, "invalid_request",
     "objects"),
    ("point-out-of-range", dict(json=plan_body(objects=[{"name": "bowl_1", "point": [2000, 1]}])), 422,
     "invalid_request", "objects.0.point.0"),
    ("point-three-values", dict(json=plan_body(objects=[{"name": "bowl_1", "point": [1, 2, 3]}])), 422,
     "invalid_request", "objects.0.point"),
    ("point-nan", dict(content=b'{"goal":"g","image":"x","objects":[{"name":"a_1","point":[NaN,1]}]}', headers=JSON),
     422, "invalid_request", "objects.0.point.0"),
    ("n-arms-zero", dict(json=plan_body(n_arms=0)), 422, "invalid_request", "n_arms"),
    ("n-arms-huge", dict(json=plan_body(n_arms=10**12)), 422, "invalid_request", "n_arms"),
    # strict wire types: no lax coercion of floats, booleans or strings into integers and back
    ("n-arms-a-float", dict(json=plan_body(n_arms=2.0)), 422, "invalid_request", "n_arms"),
    ("n-arms-a-string", dict(json=plan_body(n_arms="2")), 422, "invalid_request", "n_arms"),
    ("step-false", dict(json=plan_body(step=False)), 422, "invalid_request", "step"),
    ("max-new-tokens-a-float", dict(json=plan_body(max_new_tokens=16.0)), 422, "invalid_request", "max_new_tokens"),
    ("seed-a-float", dict(json=plan_body(seed=3.0)), 422, "invalid_request", "seed"),
    ("seed-true", dict(json=plan_body(seed=True)), 422, "invalid_request", "seed"),
    ("return-latents-one", dict(json=plan_body(return_latents=1)), 422, "invalid_request", "return_latents"),
    ("temperature-a-string", dict(json=plan_body(temperature="0.5")), 422, "invalid_request", "temperature"),
    ("temperature-true", dict(json=plan_body(temperature=True)), 422, "invalid_request", "temperature"),
    ("point-a-string", dict(json=plan_body(objects=[{"name": "bowl_1", "point": ["1", 2]}])), 422, "invalid_request",
     "objects.0.point.0"),
    ("temperature-negative", dict(json=plan_body(temperature=-1)), 422, "invalid_request", "temperature"),
    ("temperature-infinite", dict(content=b'{"goal":"g","image":"x","objects":[{"name":"a_1","point":[1,1]}],'
                                  b'"temperature":1e400}', headers=JSON), 422, "invalid_request", "temperature"),
    ("top-p-zero", dict(json=plan_body(top_p=0)), 422, "invalid_request", "top_p"),
    ("max-new-tokens-huge", dict(json=plan_body(max_new_tokens=10**9)), 422, "invalid_request", "max_new_tokens"),
    ("seed-negative", dict(json=plan_body(seed=-1)), 422, "invalid_request", "seed"),
    ("seed-over-64-bits", dict(json=plan_body(seed=2**64)), 422, "invalid_request", "seed"),
    ("seed-a-string", dict(json=plan_body(seed="seven")), 422, "invalid_request", "seed"),
    ("mode-unknown", dict(json=plan_body(mode="sometimes")), 422, "invalid_request", "mode"),
    ("actions-unknown-op", dict(json=plan_body(actions=["fly"])), 422, "invalid_request", "actions.0"),
    ("actions-repeat", dict(json=plan_body(actions=["pick", "pick"])), 422, "invalid_request", "actions"),
    ("request-id-with-space", dict(json=plan_body(request_id="a b")), 422, "invalid_request", "request_id"),
    ("step-negative", dict(json=plan_body(step=-1)), 422, "invalid_request", "step"),
    ("return-latents-a-list", dict(json=plan_body(return_latents=[1])), 422, "invalid_request", "return_latents"),
    # images
    ("image-not-base64", dict(json=plan_body(image="not base64!!")), 400, "invalid_image", "image"),
    ("image-bad-padding", dict(json=plan_body(image="abc")), 400, "invalid_image", "image"),
    ("image-not-an-image", dict(json=plan_body(image=b64(b"hello, I am text" * 10))), 400,
     "unsupported_image_format", "image"),
    ("image-gif", dict(json=plan_body(image=b64(encoded(Image.new("RGB", (8, 8)), "GIF")))), 400,
     "unsupported_image_format", "image"),
    ("image-truncated-png", dict(json=plan_body(image=b64(encoded(Image.fromarray(NOISE[:60, :60]), "PNG")[:3000]))),
     400, "invalid_image", "image"),
    ("image-truncated-jpeg", dict(json=plan_body(image=b64(encoded(Image.fromarray(NOISE), "JPEG")[:800]))),
     400, "invalid_image", "image"),
    ("image-png-header-only", dict(json=plan_body(image=b64(png_bytes()[:40]))), 400, "invalid_image", "image"),
    ("image-huge-dimensions", dict(json=plan_body(image=b64(png_header_only(100_000, 100_000)))), 400,
     "image_too_large", "image"),
    ("image-over-pixel-limit", dict(json=plan_body(image=b64(png_bytes((400, 400)))), ), 400, "image_too_large",
     "image"),
    ("image-over-byte-limit", dict(json=plan_body(image=b64(encoded(Image.fromarray(NOISE), "PNG")))), 400,
     "image_too_large", "image"),
    ("image-zero-width", dict(json=plan_body(image=b64(png_header_only(0, 10)))), 400, "invalid_image", "image"),
    # the model's processor cannot resize an image whose sides differ more than 200 times
    ("image-300x1", dict(json=plan_body(image=png_b64((300, 1)))), 400, "invalid_image", "image"),
    ("image-16x4000", dict(json=plan_body(image=png_b64((16, 4000)))), 400, "invalid_image", "image"),
    # routing
    ("unknown-planner", dict(json=plan_body(planner="gpt-9")), 404, "unknown_planner", "planner"),
    ("body-over-limit", dict(json=plan_body(goal="x", constraints=["y" * 400] * 600)), 413, "body_too_large", None),
]

WRONG_ROUTES = [
    ("GET", "/plan", 405, "method_not_allowed"),
    ("PUT", "/plan", 405, "method_not_allowed"),
    ("DELETE", "/health", 405, "method_not_allowed"),
    ("POST", "/ready", 405, "method_not_allowed"),
    ("GET", "/plans", 404, "not_found"),
    ("POST", "/v2/plan", 404, "not_found"),
    ("GET", "/%00", 404, "not_found"),
    ("GET", "/" + "a" * 5000, 404, "not_found"),
    ("OPTIONS", "/plan", 405, "method_not_allowed"),
    ("PATCH", "/v1/chat/completions", 405, "method_not_allowed"),
]


def check_error(response: httpx.Response, status: int, code: str, field=None) -> None:
    assert response.status_code == status, response.text
    assert response.headers["content-type"] == "application/json"
    error = ErrorBody.model_validate(response.json()).error
    assert error.code == code, error
    assert error.field == field, error
    assert error.message


@pytest.mark.parametrize("kwargs,status,code,field", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_plan_request(url, kwargs, status, code, field):
    check_error(httpx.post(url + "/plan", **kwargs), status, code, field)


@pytest.mark.parametrize("method,path,status,code", WRONG_ROUTES, ids=[f"{m} {p}" for m, p, *_ in WRONG_ROUTES])
def test_wrong_method_or_path(url, method, path, status, code):
    check_error(httpx.request(method, url + path), status, code)


@pytest.mark.parametrize(
    "image",
    [
        Image.fromarray(NOISE[:40, :40]).convert("RGBA"),
        Image.fromarray(NOISE[:40, :40]).convert("L"),
        Image.fromarray(NOISE[:40, :40]).convert("P"),
        Image.fromarray((NOISE[:40, :40, 0].astype(np.uint16) * 257)),
        Image.new("RGB", (1, 1)),
    ],
    ids=["rgba", "grey", "palette", "16-bit", "1x1"],
)
def test_unusual_but_valid_png_is_accepted(url, image):
    assert httpx.post(url + "/plan", json=plan_body(image=b64(encoded(image, "PNG")))).status_code == 200


@pytest.mark.parametrize("size", [(200, 1), (1, 200), (4000, 20)], ids=["200x1", "1x200", "4000x20"])
def test_an_aspect_ratio_up_to_200_is_accepted(url, size):
    assert httpx.post(url + "/plan", json=plan_body(image=png_b64(size))).status_code == 200


@pytest.mark.parametrize(
    "content_type", ["application/json", "application/json; charset=utf-8", "Application/JSON",
                     "application/vnd.apivot+json", "application/json ;charset=utf-8"]
)
def test_json_media_types_with_parameters_are_accepted(url, content_type):
    response = httpx.post(url + "/plan", content=json.dumps(plan_body()).encode(), headers={"Content-Type": content_type})
    assert response.status_code == 200, response.text


@pytest.fixture
def chunked_body():
    """A fresh chunked upload of 300 kB (over MAX_BODY) for each test: a generator is used up by one request."""
    return (b"x" * 50_000 for _ in range(6))


def test_a_chunked_body_over_the_limit_is_a_413(url, chunked_body):
    check_error(httpx.post(url + "/plan", content=chunked_body, headers=JSON), 413, "body_too_large")


def _body_of_size(size: int) -> bytes:
    """A valid plan body padded (with whitespace, still valid JSON) to exactly ``size`` bytes."""
    body = json.dumps(plan_body()).encode()
    return body + b" " * (size - len(body))


@pytest.mark.parametrize("chunked", [False, True], ids=["content-length", "chunked"])
def test_a_body_of_exactly_the_limit_is_read_and_one_byte_more_is_a_413(url, chunked):
    def send(body: bytes) -> httpx.Response:
        content = (body[i : i + 40_000] for i in range(0, len(body), 40_000)) if chunked else body
        return httpx.post(url + "/plan", content=content, headers=JSON)

    assert send(_body_of_size(MAX_BODY)).status_code == 200
    check_error(send(_body_of_size(MAX_BODY + 1)), 413, "body_too_large")


def test_the_message_lists_eight_problems_and_counts_the_rest(url):
    body = plan_body(objects=[{"name": f"o {i}", "point": [1, 1]} for i in range(11)])
    response = httpx.post(url + "/plan", json=body)
    check_error(response, 422, "invalid_request", "objects.0.name")
    message = response.json()["error"]["message"]
    assert message.count("objects.") == 8 and "objects.7.name" in message and "objects.8.name" not in message
    assert message.endswith("... and 3 more")


def test_nine_problems_list_eight_and_count_one(url):
    body = plan_body(objects=[{"name": f"o {i}", "point": [1, 1]} for i in range(9)])
    message = httpx.post(url + "/plan", json=body).json()["error"]["message"]
    assert message.count("objects.") == 8 and message.endswith("; ... and 1 more")


@pytest.mark.parametrize(
    "body, message",
    [(plan_body(temprature=0.5), "temprature: unknown field"),
     ({"image": "x", "objects": [OBJ]}, "goal: Field required"),
     ([], "body: Input should be a valid dictionary"),
     (plan_body(colour="red", n_arms=0), "n_arms: Input should be greater than or equal to 1; colour: unknown field")],
    ids=["unknown", "missing", "not-an-object", "two-kinds"],
)
def test_each_problem_is_named_with_its_place_and_reason(url, body, message):
    assert httpx.post(url + "/plan", json=body).json()["error"]["message"].startswith(message)


def test_exactly_eight_problems_are_all_listed(url):
    body = plan_body(objects=[{"name": f"o {i}", "point": [1, 1]} for i in range(8)])
    message = httpx.post(url + "/plan", json=body).json()["error"]["message"]
    assert message.count("objects.") == 8 and "more" not in message


def test_a_405_names_the_allowed_methods(url):
    response = httpx.get(url + "/plan")
    check_error(response, 405, "method_not_allowed")
    assert response.headers["allow"] == "POST"


def test_jpeg_is_accepted(url):
    assert httpx.post(url + "/plan", json=plan_body(image=b64(encoded(Image.fromarray(NOISE[:50]), "JPEG")))).status_code == 200


def test_declared_length_over_the_limit_is_refused_before_reading(url):
    host, port = url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=10) as conn:
        conn.sendall(
            f"POST /plan HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\nConnection: close\r\n"
            f"Content-Length: {MAX_BODY + 1}\r\n\r\n{{}}".encode()
        )
        received = b""
        while chunk := conn.recv(65536):  # the server answers without waiting for the rest, then closes
            received += chunk
    head, _, body = received.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 413 ")
    assert ErrorBody.model_validate_json(body).error.code == "body_too_large"


def test_a_bug_is_a_json_500_naming_the_exception_type_only(url):
    response = httpx.get(url + "/test/bug")
    check_error(response, 500, "internal_error")
    assert response.json()["error"]["message"] == "internal error (RuntimeError); see the server log"
    assert "boom" not in response.text


@pytest.mark.parametrize(
    "path, status, code, message",
    [("/test/http-409", 409, "invalid_request", "conflict here"), ("/test/http-502", 502, "internal_error",
                                                                     "bad gateway here"),
     ("/test/http-400", 400, "invalid_json", "the request body is not valid JSON"),
     ("/test/http-499", 499, "invalid_request", "client went away"),
     ("/test/http-500", 500, "internal_error", "raised as a 500")],
)
def test_an_unmapped_http_exception_keeps_its_status_in_the_contracts_shape(url, path, status, code, message):
    response = httpx.get(url + path)
    check_error(response, status, code)
    assert response.json()["error"]["message"] == message
    if status == 502:
        assert response.headers["x-up"] == "1"  # its headers are kept


def test_the_schema_documents_each_status_with_its_codes(url):
    paths = httpx.get(url + "/openapi.json").json()["paths"]
    responses = paths["/plan"]["post"]["responses"]
    for status in ("400", "404", "408", "413", "415", "422", "500", "503", "504"):
        assert responses[status]["description"] == "error codes: " + ", ".join(ERROR_CODES[int(status)])
        schema = responses[status]["content"]["application/json"]["schema"]
        assert schema == {"$ref": "#/components/schemas/ErrorBody"}
    assert set(paths["/health"]["get"]["responses"]) == {"200", "500", "503"}


def test_no_request_in_the_corpus_produced_a_500(url):
    metrics = httpx.get(url + "/metrics").text
    assert 'route="/plan",status="500"' not in metrics
    assert 'status="400"' in metrics and 'status="422"' in metrics


def test_a_validation_failure_without_details_is_still_a_422_in_the_contracts_shape():
    # pydantic never raises one with an empty list today; the handler must not index into it if it ever does.
    from server.errors import validation_error

    error = validation_error([])
    assert (error.status_code, error.code, error.field) == (422, "invalid_request", None)
    assert error.message == "the request is not valid"


def test_a_404_names_the_method_and_the_path_cut_at_200_characters(url):
    assert httpx.delete(url + "/nowhere").json()["error"]["message"] == "no route DELETE /nowhere"
    long = "/" + "p" * 300
    message = httpx.get(url + long).json()["error"]["message"]
    assert message == f"no route GET {long[:200]}"
