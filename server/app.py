"""The FastAPI app: routes over a PlannerService, the Guard in front, one error shape for everything."""

from __future__ import annotations

import asyncio
import functools
import importlib.metadata
import platform
from contextlib import asynccontextmanager
from typing import Literal, Optional

import anyio
from fastapi import Depends, FastAPI, Request
from fastapi.openapi.utils import get_openapi
from fastapi.responses import Response
from pydantic import BaseModel
from starlette.types import Scope

from apivot_client.models import SCHEMA_VERSION, PlannersResponse, PlanRequest, PlanResponse, ReadyResponse

from .config import ServerConfig
from .errors import error_responses, install_error_handlers, require_json
from .guard import OPEN_PATHS, Guard, disconnected, request_state
from .metrics import ServiceMetrics
from .openai_compat import router as openai_router
from .service import PlannerService
from .streaming import STREAM_RESPONSE, open_plan_stream, plan_events

VERSIONED_PACKAGES = ("apivot", "apivot-client", "torch", "transformers", "peft", "fastapi", "uvicorn", "pydantic")


class HealthResponse(BaseModel):
    status: str = "ok"


class VersionResponse(BaseModel):
    schema_version: str
    python: str
    packages: dict[str, Optional[str]]
    device: str


def _package_version(name: str) -> Optional[str]:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


@functools.lru_cache(maxsize=1)
def _device() -> str:
    import torch  # imported on first /version only: planners without a model never need it

    if torch.cuda.is_available():
        return f"cuda ({torch.cuda.get_device_name(0)}, CUDA {torch.version.cuda})"
    return "cpu"


def create_app(config: Optional[ServerConfig] = None) -> FastAPI:
    config = config or ServerConfig()
    config.validate()
    metrics = ServiceMetrics()
    service = PlannerService(config, metrics)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        service.start_loading()
        trimmer = asyncio.ensure_future(service.trim_heap(config.heap_trim_s)) if config.heap_trim_s else None
        try:
            yield
        finally:
            if trimmer is not None:
                trimmer.cancel()
        await anyio.to_thread.run_sync(service.close)

    app = FastAPI(
        title="APIVOT planner service",
        version=_package_version("apivot") or "0",
        description=(
            "POST an observation (image, goal, objects) and get APIVOT's interleaved language / visual-thought "
            "trace and a parsed, validated plan. Errors are `{\"error\": {\"code\", \"message\", \"field\"}}`."
        ),
        lifespan=lifespan,
    )
    app.state.service = service
    app.state.metrics = metrics
    install_error_handlers(app)

    @app.get("/health", response_model=HealthResponse, responses=error_responses(), tags=["ops"])
    async def health() -> HealthResponse:
        """Alive (answers while planners load). Never needs the API key."""
        return HealthResponse()

    @app.get("/ready", response_model=ReadyResponse, responses=error_responses(401, 503), tags=["ops"])
    async def ready() -> ReadyResponse:
        """Every planner loaded and warmed; 503 until then. `in_flight`: each planner's admitted calls."""
        service.require_ready()
        in_flight = {name: worker.admitted for name, worker in service.workers.items()}
        return ReadyResponse(ready=True, planners=list(service.workers), in_flight=in_flight)

    @app.get("/planners", response_model=PlannersResponse, responses=error_responses(401, 503), tags=["plan"])
    async def planners() -> PlannersResponse:
        """The hosted planners and the default one."""
        service.require_ready()
        return PlannersResponse(planners=[w.info for w in service.workers.values()], default=service.default_planner)

    @app.get("/version", response_model=VersionResponse, responses=error_responses(401), tags=["ops"])
    async def version() -> VersionResponse:
        """Package versions and the compute device."""
        return VersionResponse(
            schema_version=SCHEMA_VERSION,
            python=platform.python_version(),
            packages={name: _package_version(name) for name in VERSIONED_PACKAGES},
            device=await anyio.to_thread.run_sync(_device),
        )

    @app.get("/metrics", response_class=Response, responses=error_responses(401), tags=["ops"])
    async def prometheus_metrics() -> Response:
        """Prometheus text format: requests by route/planner/status, latency histograms, tokens, calls in flight."""
        return Response(metrics.exposition(), media_type="text/plain; version=0.0.4; charset=utf-8")

    @app.post(
        "/plan",
        response_model=PlanResponse,
        responses={**error_responses(400, 401, 404, 408, 413, 415, 422, 503, 504), **STREAM_RESPONSE},
        dependencies=[Depends(require_json)],
        tags=["plan"],
    )
    async def plan(body: PlanRequest, request: Request) -> PlanResponse:
        """Plan for one observation. A model answer that does not parse is still a 200, with `invalid_actions`."""
        state = request_state(request.scope)
        if body.request_id is not None:
            state["request_id"] = body.request_id
        state["planner"] = body.planner or (service.default_planner if service.workers else None)
        if body.stream:
            events = await open_plan_stream(service, body, state["request_id"],
                                            functools.partial(disconnected, request.receive))
            return plan_events(events)
        return await service.plan(body, state["request_id"], functools.partial(disconnected, request.receive))

    app.include_router(openai_router)
    app.openapi = functools.partial(openapi_schema, app, "required" if config.api_key else "none")

    known_paths = set(app.openapi()["paths"])

    def count_response(scope: Scope, status: int) -> None:
        route = scope["path"] if scope["path"] in known_paths else "other"
        planner = request_state(scope).get("planner") or ""
        metrics.requests.labels(route, planner if planner in service.workers else "", str(status)).inc()

    app.add_middleware(
        Guard,
        api_key=config.api_key,
        max_body_bytes=config.max_body_bytes,
        body_timeout_s=config.body_timeout_s,
        on_response=count_response,
    )
    return app


AuthMode = Literal["required", "none", "either"]


def openapi_schema(app: FastAPI, auth: AuthMode) -> dict:
    """The generated schema with the security of the server's mode: ``required`` (it has an API key: bearer on
    every route but the open ones, 401 documented), ``none`` (no key: no security, no 401), or ``either`` (the
    committed openapi.yaml, which describes both: the bearer requirement is optional)."""
    if app.openapi_schema is not None and auth != "either":
        return app.openapi_schema
    schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    if auth == "none":
        for operations in schema["paths"].values():
            for operation in operations.values():
                operation["responses"].pop("401", None)
    else:
        schema.setdefault("components", {})["securitySchemes"] = {
            "bearer": {"type": "http", "scheme": "bearer", "description": "The server's API key (--api-key)."}
        }
        schema["security"] = [{"bearer": []}] if auth == "required" else [{"bearer": []}, {}]
        for path in OPEN_PATHS:
            for operation in schema["paths"].get(path, {}).values():
                operation["security"] = []
    if auth != "either":
        app.openapi_schema = schema
    return schema
