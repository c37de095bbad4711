"""The planners a server hosts, and the one path every plan call takes through them.

Each planner gets one worker thread (generation never runs on the event loop) and a bounded admission count: a
call beyond ``queue_size`` is refused at once with 503 and a Retry-After estimated from recent service times.
The request's deadline goes to ``Planner.plan``; the answer is a 504 at the deadline even if a planner overruns.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable, Optional

import anyio

from apivot_client.models import CheckpointIdentity, PlannerInfo, PlanRequest, PlanResponse, Timing
from planner.interface import DeadlineExceeded, Planner, PlanRequestError, PlanResult, check_deadline
from planner.manifest import Manifest
from planner.registry import load_planner

from .config import CheckpointSpec, ServerConfig
from .errors import ApiError
from .images import ImageLimits, decode_image
from .metrics import ServiceMetrics

log = logging.getLogger("apivot.server")


@dataclass
class _Done:
    started: float  # perf_counter when the worker picked the call up
    result: PlanResult


class PlannerWorker:
    """One hosted planner: its thread, its admission count and its recent service time."""

    def __init__(self, planner: Planner, queue_size: int, metrics: ServiceMetrics):
        self.planner = planner
        self.info: PlannerInfo = planner.info()
        self.identity: CheckpointIdentity = planner.identity()
        self.queue_size = queue_size
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"planner-{planner.name}")
        self._lock = threading.Lock()
        self._admitted = 0
        self._mean_service_s = 1.0  # until measured
        self._in_flight = metrics.in_flight.labels(planner.name)

    def submit(self, job: Callable[[], _Done]) -> Future:
        with self._lock:
            if self._admitted >= self.queue_size:
                wait_s = max(1, math.ceil(self._mean_service_s * self._admitted))
                raise ApiError(
                    503,
                    "queue_full",
                    f"planner {self.planner.name!r} has {self._admitted} calls in progress (the limit); retry later",
                    headers={"Retry-After": str(wait_s)},
                )
            self._admitted += 1
        self._in_flight.inc()
        future = self._executor.submit(job)
        future.add_done_callback(self._release)
        return future

    def _release(self, future: Future) -> None:
        with self._lock:
            self._admitted -= 1
            if not future.cancelled() and future.exception() is None:
                service_s = time.perf_counter() - future.result().started
                self._mean_service_s = 0.8 * self._mean_service_s + 0.2 * service_s
        self._in_flight.dec()

    def close(self) -> None:
        self._executor.shutdown(wait=True, cancel_futures=True)


class PlannerService:
    def __init__(self, config: ServerConfig, metrics: ServiceMetrics):
        self.config = config
        self.metrics = metrics
        self.image_limits = ImageLimits(config.max_image_bytes, config.max_image_pixels)
        self.workers: dict[str, PlannerWorker] = {}
        self.ready = False
        self.load_error: Optional[str] = None
        self.on_load_failure: Callable[[str], None] = lambda message: None
        self._loader: Optional[threading.Thread] = None

    # -- loading -------------------------------------------------------------------------------------------------

    def start_loading(self) -> None:
        """Load and warm every checkpoint in a background thread; /health answers meanwhile, /ready after."""
        self._loader = threading.Thread(target=self._load_all, name="planner-loader", daemon=True)
        self._loader.start()

    def _load_all(self) -> None:
        if self.config.torch_threads is not None:
            import torch  # only when asked: a server of non-model planners never imports it

            torch.set_num_threads(self.config.torch_threads)  # process-wide; planner threads start after this
        for spec in self.config.checkpoints:
            try:
                self._load(spec)
            except Exception as exc:  # any failure to load is fatal for the server, reported with its checkpoint
                self.load_error = f"checkpoint {spec.path}: {type(exc).__name__}: {exc}"
                log.exception("failed to load %s", spec.path)
                self.on_load_failure(self.load_error)
                return
        self.ready = bool(self.workers)
        log.info("ready: %s", ", ".join(self.workers) or "no planners")

    def _load(self, spec: CheckpointSpec) -> None:
        started = time.perf_counter()
        manifest = Manifest.load(spec.path)
        options = {"compile_decode": self.config.compile_decode} if manifest.kind == "model" else {}  # a model's own
        planner = load_planner(spec.path, name=spec.name, manifest=manifest, **options)
        planner.warmup()
        self.workers[planner.name] = PlannerWorker(planner, self.config.queue_size, self.metrics)
        log.info("loaded planner %s (%s) in %.1fs", planner.name, planner.kind, time.perf_counter() - started)

    def close(self) -> None:
        if self._loader is not None:
            self._loader.join()
        for worker in self.workers.values():
            worker.close()

    # -- serving -------------------------------------------------------------------------------------------------

    def require_ready(self) -> None:
        if self.load_error is not None:
            raise ApiError(503, "not_ready", f"the server failed to load its planners: {self.load_error}")
        if not self.ready:
            raise ApiError(503, "not_ready", "planners are still loading", headers={"Retry-After": "1"})

    @property
    def default_planner(self) -> str:
        return next(iter(self.workers))

    def worker(self, name: Optional[str]) -> PlannerWorker:
        self.require_ready()
        worker = self.workers.get(name or self.default_planner)
        if worker is None:
            raise ApiError(404, "unknown_planner", f"no planner {name!r}; hosted: {', '.join(self.workers)}", "planner")
        return worker

    async def plan(self, request: PlanRequest, plan_id: str) -> PlanResponse:
        arrival = time.perf_counter()
        deadline = time.monotonic() + self.config.request_timeout_s
        worker = self.worker(request.planner)
        if request.mode == "oracle" and worker.info.kind != "model":
            raise ApiError(422, "invalid_request", f"mode: planner {worker.planner.name!r} ({worker.info.kind}) has no "
                           "visual thoughts; mode 'oracle' needs a model planner", field="mode")
        image = await anyio.to_thread.run_sync(decode_image, request.image, self.image_limits)
        oracle_images = None
        if request.oracle_images:
            oracle_images = [await anyio.to_thread.run_sync(decode_image, data, self.image_limits, f"oracle_images.{i}")
                             for i, data in enumerate(request.oracle_images)]
        decoded = time.perf_counter()

        def job() -> _Done:
            started = time.perf_counter()
            check_deadline(deadline)
            return _Done(started, worker.planner.plan(request, image, deadline=deadline, oracle_images=oracle_images))

        future = worker.submit(job)
        try:
            done = await asyncio.wait_for(asyncio.wrap_future(future), timeout=deadline - time.monotonic())
        except (asyncio.TimeoutError, DeadlineExceeded):
            raise ApiError(
                504, "deadline_exceeded", f"no plan within the server's timeout of {self.config.request_timeout_s:g} s"
            ) from None
        except PlanRequestError as exc:  # e.g. a symbolic planner could not read the goal sentence
            field = exc.field or "body"
            raise ApiError(422, "invalid_request", f"{field}: {exc}", field=exc.field) from None
        result = done.result
        total_s = time.perf_counter() - arrival
        queue_s = done.started - decoded
        response = PlanResponse(
            id=plan_id,
            planner=worker.planner.name,
            checkpoint=worker.identity,
            mode=request.mode,
            seed=result.seed,
            trace=result.trace,
            steps=result.steps,
            actions=result.actions,
            invalid_actions=result.invalid_actions,
            finish_reason=result.finish_reason,
            usage=result.usage,
            timing=Timing(
                queue_ms=queue_s * 1000.0,
                preprocess_ms=(decoded - arrival) * 1000.0 + result.preprocess_ms,
                prefill_ms=result.prefill_ms,
                decode_ms=result.decode_ms,
                total_ms=total_s * 1000.0,
            ),
            latents=result.latents if request.return_latents else None,
        )
        self.metrics.observe_plan(worker.planner.name, result.usage, total_s, queue_s)
        return response
