"""The planner service over real HTTP on loopback: routes, planner selection, ids, metrics, concurrency, auth."""

import asyncio
import sys

import httpx
import pytest
import yaml

from apivot_client.models import ErrorBody, PlannersResponse, PlanResponse
from server.__main__ import openapi_yaml
from server.config import ServerConfig

from test_server_common import OBJECTS, RANDOM_CHECKPOINT, ROOT, plan_body, png_b64, serve


@pytest.fixture(scope="module")
def url():
    with serve(RANDOM_CHECKPOINT, f"floor={RANDOM_CHECKPOINT}") as server:
        yield server.url


def test_ops_routes(url):
    assert httpx.get(url + "/health").json() == {"status": "ok"}
    assert httpx.get(url + "/ready").json() == {"ready": True, "planners": ["random", "floor"],
                                                 "in_flight": {"random": 0, "floor": 0}}
    planners = PlannersResponse.model_validate(httpx.get(url + "/planners").json())
    assert planners.default == "random"
    assert [(p.name, p.kind, p.checkpoint) for p in planners.planners] == [
        ("random", "random", "random"),
        ("floor", "random", "random"),
    ]
    version = httpx.get(url + "/version").json()
    assert version["packages"]["fastapi"] and version["packages"]["apivot"] and version["device"]
    assert version["python"] == ".".join(map(str, sys.version_info[:3]))


def test_plan_returns_the_contract(url):
    response = httpx.post(url + "/plan", json=plan_body(seed=11))
    assert response.status_code == 200
    plan = PlanResponse.model_validate(response.json())
    assert plan.planner == "random" and plan.checkpoint.name == "random" and len(plan.checkpoint.hash) == 16
    assert plan.seed == 11 and plan.mode == "adaptive" and plan.finish_reason == "stop"
    assert plan.actions and plan.invalid_actions == [] and plan.latents is None
    assert {a.object for a in plan.actions} <= {o["name"] for o in OBJECTS}
    assert response.headers["x-request-id"] == plan.id and len(plan.id) == 32
    timing = plan.timing
    assert timing.total_ms >= timing.queue_ms + timing.preprocess_ms + timing.decode_ms > 0


def test_request_id_from_the_body_or_the_header_is_echoed(url):
    by_body = httpx.post(url + "/plan", json=plan_body(request_id="ep7:step-3"), headers={"X-Request-Id": "hdr-1"})
    assert by_body.json()["id"] == "ep7:step-3" and by_body.headers["x-request-id"] == "ep7:step-3"
    by_header = httpx.post(url + "/plan", json=plan_body(), headers={"X-Request-Id": "hdr-2"})
    assert by_header.json()["id"] == "hdr-2" and by_header.headers["x-request-id"] == "hdr-2"
    assert httpx.get(url + "/health", headers={"X-Request-Id": "h-9"}).headers["x-request-id"] == "h-9"
    not_an_id = httpx.get(url + "/health", headers={"X-Request-Id": "bad id with spaces"})
    assert len(not_an_id.headers["x-request-id"]) == 32  # replaced by a generated one, never reflected raw


def test_planner_is_chosen_per_request(url):
    by_default = PlanResponse.model_validate(httpx.post(url + "/plan", json=plan_body(seed=5)).json())
    floor = PlanResponse.model_validate(httpx.post(url + "/plan", json=plan_body(seed=5, planner="floor")).json())
    assert (by_default.planner, floor.planner) == ("random", "floor")
    assert floor.checkpoint == by_default.checkpoint and floor.trace == by_default.trace


def test_image_may_come_as_a_data_url(url):
    body = plan_body(seed=1, image="data:image/png;base64," + png_b64())
    assert httpx.post(url + "/plan", json=body).status_code == 200


def test_metrics_count_requests_latency_and_in_flight(url):
    def sample(text: str, prefix: str) -> float:
        lines = [line for line in text.splitlines() if line.startswith(prefix)]
        return float(lines[0].rsplit(" ", 1)[1]) if lines else 0.0

    plan_ok = 'apivot_requests_total{planner="floor",route="/plan",status="200"}'
    bad = 'apivot_requests_total{planner="",route="/plan",status="422"}'
    count = 'apivot_plan_seconds_count{planner="floor"}'
    before = httpx.get(url + "/metrics").text
    httpx.post(url + "/plan", json=plan_body(planner="floor"))
    httpx.post(url + "/plan", json={"goal": "x"})
    after = httpx.get(url + "/metrics")
    assert after.headers["content-type"].startswith("text/plain")
    assert sample(after.text, plan_ok) == sample(before, plan_ok) + 1
    assert sample(after.text, bad) == sample(before, bad) + 1
    assert sample(after.text, count) == sample(before, count) + 1
    assert sample(after.text, 'apivot_in_flight{planner="floor"}') == 0


async def _plan_all(url: str, bodies: list[dict]) -> list[dict]:
    async with httpx.AsyncClient(base_url=url, timeout=120) as client:
        responses = await asyncio.gather(*(client.post("/plan", json=b) for b in bodies))
    assert [r.status_code for r in responses] == [200] * len(bodies)
    return [r.json() for r in responses]


def _outcome(plan: dict) -> tuple:
    return plan["trace"], plan["actions"], plan["invalid_actions"], plan["usage"], plan["seed"]


def test_concurrent_requests_get_what_each_gets_alone(url):
    bodies = [plan_body(seed=seed, temperature=0.8, top_p=0.9, request_id=f"c{seed}") for seed in range(8)]
    alone = [_outcome(httpx.post(url + "/plan", json=b).json()) for b in bodies]
    together = [_outcome(p) for p in asyncio.run(_plan_all(url, bodies))]
    assert together == alone
    assert len({t[0] for t in alone}) == 8


def test_past_the_request_timeout_is_a_504():
    with serve(RANDOM_CHECKPOINT, request_timeout_s=1e-6) as server:
        response = httpx.post(server.url + "/plan", json=plan_body())
    assert response.status_code == 504
    assert ErrorBody.model_validate(response.json()).error.code == "deadline_exceeded"


def test_api_key_guards_every_route_but_health():
    with serve(RANDOM_CHECKPOINT, api_key="s3cret") as server:
        good = {"Authorization": "Bearer s3cret"}
        assert httpx.get(server.url + "/health").status_code == 200
        for method, path in [("GET", "/ready"), ("GET", "/planners"), ("GET", "/version"), ("GET", "/metrics"),
                             ("POST", "/plan"), ("GET", "/openapi.json"), ("GET", "/no-such-route")]:
            for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": "Basic s3cret"}):
                response = httpx.request(method, server.url + path, headers=headers, json=plan_body())
                assert response.status_code == 401, (method, path, headers)
                assert response.json()["error"]["code"] == "unauthorized"
                assert response.headers["www-authenticate"] == "Bearer"
        assert httpx.post(server.url + "/plan", json=plan_body(), headers=good).status_code == 200
        assert httpx.get(server.url + "/ready", headers=good).status_code == 200


def test_binds_loopback_by_default():
    assert ServerConfig().host == "127.0.0.1"


def test_openapi_yaml_is_the_generated_schema():
    committed = (ROOT / "openapi.yaml").read_text()
    assert committed == openapi_yaml(), "openapi.yaml is stale: run `make openapi`"
    paths = yaml.safe_load(committed)["paths"]
    assert {"/plan", "/health", "/ready", "/planners", "/version", "/metrics", "/v1/chat/completions"} <= set(paths)
    assert paths["/health"]["get"]["security"] == []


def test_the_served_schema_states_the_servers_own_auth_mode(url):
    open_schema = httpx.get(url + "/openapi.json").json()
    assert "security" not in open_schema and "securitySchemes" not in open_schema.get("components", {})
    assert all("401" not in op["responses"] for ops in open_schema["paths"].values() for op in ops.values())
    with serve(RANDOM_CHECKPOINT, api_key="k3y") as keyed:
        schema = httpx.get(keyed.url + "/openapi.json", headers={"Authorization": "Bearer k3y"}).json()
    assert schema["security"] == [{"bearer": []}]
    assert schema["components"]["securitySchemes"]["bearer"]["scheme"] == "bearer"
    assert schema["paths"]["/health"]["get"]["security"] == []
    assert "401" in schema["paths"]["/plan"]["post"]["responses"]


def test_the_committed_schema_makes_the_key_optional_and_documents_500_and_503_everywhere():
    schema = yaml.safe_load((ROOT / "openapi.yaml").read_text())
    assert schema["security"] == [{"bearer": []}, {}]
    for path, operations in schema["paths"].items():
        for method, operation in operations.items():
            for status in ("500", "503"):
                body = operation["responses"][status]["content"]["application/json"]["schema"]
                assert body == {"$ref": "#/components/schemas/ErrorBody"}, (method, path, status)
    plan = schema["paths"]["/plan"]["post"]["responses"]
    assert {"400", "401", "404", "408", "413", "415", "422", "503", "504"} <= set(plan)
    assert "shutting_down" in plan["503"]["description"] and "prompt_too_long" in plan["422"]["description"]
