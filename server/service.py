"""The planners a server hosts, and the one path every plan call takes through them.

Each planner gets one worker thread (generation never runs on the event loop) and a bounded admission count. A plan
call is admitted first — beyond ``queue_size`` it is refused at once with 503 and a Retry-After estimated from
recent service times — and only then is its image decoded, in a pool of ``decode_workers`` threads shared by all
planners; then it waits for its planner's worker. Work per call is bounded at every stage:

- the deadline (arrival + ``request_timeout_s``) goes to ``Planner.plan``, which checks it between units of work
  (the model planner: before every decode step and every layer of the prefill), and the answer is a 504 at it;
- a client that disconnects cancels its call (the worker drops it at its next check);
- a shutdown (``begin_drain``) refuses new calls with 503 ``shutting_down`` and lets admitted ones finish until the
  grace period ends; those still running then are cancelled and answered 503 ``shutting_down`` too.
"""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Awaitable, Callable, Optional, TypeVar

import anyio

from apivot_client.models import CheckpointIdentity, PlannerInfo, PlanRequest, PlanResponse, Timing
from planner.interface import Cancelled, DeadlineExceeded, Planner, PlanRequestError, PlanResult, check_deadline
from planner.manifest import Manifest, verify_hashes
from planner.registry import load_planner

from .config import CheckpointSpec, ServerConfig
from .errors import ApiError
from .images import ImageLimits, decode_image
from .memory import release_free_heap
from .metrics import ServiceMetrics

log = logging.getLogger("apivot.server")
T = TypeVar("T")
# Status recorded (metrics, log) for a call whose client went away: nobody receives it (nginx's convention).
CLIENT_CLOSED = 499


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
        # One thread per call the planner runs at once: 1, or its batch size when it batches (planner.batching).
        self._executor = ThreadPoolExecutor(max_workers=planner.concurrency, thread_name_prefix=f"planner-{planner.name}")
        self._lock = threading.Lock()
        self._admitted = 0
        self._mean_service_s = 1.0  # until measured
        self._in_flight = metrics.in_flight.labels(planner.name)

    def admit(self) -> None:
        """Count a call in, or refuse it (503 ``queue_full``) when ``queue_size`` calls are in already. An admitted
        call is counted out by ``release`` or, once submitted, when its job ends."""
        with self._lock:
            if self._admitted >= self.queue_size:
                wait_s = max(1, math.ceil(self._mean_service_s * self._admitted / self.planner.concurrency))
                raise ApiError(
                    503,
                    "queue_full",
                    f"planner {self.planner.name!r} has {self._admitted} calls in progress (the limit); retry later",
                    headers={"Retry-After": str(wait_s)},
                )
            self._admitted += 1
        self._in_flight.inc()

    @property
    def admitted(self) -> int:
        return self._admitted

    def release(self) -> None:
        with self._lock:
            self._admitted -= 1
        self._in_flight.dec()

    def submit(self, job: Callable[[], _Done]) -> Future:
        """Queue an admitted call's job on the worker thread; it is counted out when it ends."""
        future = self._executor.submit(job)
        future.add_done_callback(self._job_ended)
        return future

    def _job_ended(self, future: Future) -> None:
        if not future.cancelled() and future.exception() is None:
            service_s = time.perf_counter() - future.result().started
            with self._lock:
                self._mean_service_s = 0.8 * self._mean_service_s + 0.2 * service_s
        self.release()

    def close(self) -> None:
        self._executor.shutdown(wait=True, cancel_futures=True)
        self.planner.close()


@dataclass
class _Call:
    """What every stage of one plan call checks: its deadline and whether it was given up on."""

    deadline: float  # time.monotonic()
    cancelled: threading.Event = field(default_factory=threading.Event)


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
        # Bounds how many images are decoded at once (and so their memory), whatever the number of callers.
        self._decode_pool = ThreadPoolExecutor(max_workers=config.decode_workers, thread_name_prefix="image-decode")
        self.draining = False
        self._cut_off = asyncio.Event()  # set when the drain's grace period is over
        self._calls_since_trim = 0  # plan calls ended since the heap was last trimmed
        self._bases = None  # --share-base: the base models loaded so far (planner.modeling.SharedBases)

    # -- loading -------------------------------------------------------------------------------------------------

    def start_loading(self) -> None:
        """Load and warm every checkpoint in a background thread; /health answers meanwhile, /ready after."""
        self._loader = threading.Thread(target=self._load_all, name="planner-loader", daemon=True)
        self._loader.start()

    def _load_all(self) -> None:
        if self.config.torch_threads is not None:
            import torch  # only when asked: a server of non-model planners never imports it

            torch.set_num_threads(self.config.torch_threads)  # process-wide; planner threads start after this
        if self.config.share_base:
            from planner.modeling import SharedBases

            self._bases = SharedBases()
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
        if self.config.verify_checkpoints:
            verify_hashes(spec.path)
            log.info("verified the files of %s against its hashes in %.1fs", spec.path, time.perf_counter() - started)
        manifest = Manifest.load(spec.path)
        options = {}  # a model's own
        if manifest.kind == "model":
            options = {**self.config.model_options(), "bases": self._bases}
        planner = load_planner(spec.path, name=spec.name, manifest=manifest, **options)
        planner.warmup()
        self.workers[planner.name] = PlannerWorker(planner, self.config.queue_size, self.metrics)
        log.info("loaded planner %s (%s) in %.1fs", planner.name, planner.kind, time.perf_counter() - started)

    def close(self) -> None:
        if self._loader is not None:
            self._loader.join()
        self._decode_pool.shutdown(wait=True, cancel_futures=True)
        for worker in self.workers.values():
            worker.close()

    # -- shutting down -------------------------------------------------------------------------------------------

    def begin_drain(self, grace_s: float) -> None:
        """Refuse new calls from now on; cut off the admitted ones still running ``grace_s`` seconds from now.
        Called on the event loop when the server starts shutting down."""
        self.draining = True
        asyncio.get_running_loop().call_later(grace_s, self._cut_off.set)
        log.info("shutting down: %d plan call(s) in progress get up to %g s", self.in_progress, grace_s)

    @property
    def in_progress(self) -> int:
        return sum(worker.admitted for worker in self.workers.values())

    def _shutting_down(self) -> ApiError:
        retry_s = max(1, math.ceil(self.config.shutdown_grace_s))
        return ApiError(503, "shutting_down", "the server is shutting down; retry on another instance or later",
                        headers={"Retry-After": str(retry_s)})

    # -- serving -------------------------------------------------------------------------------------------------

    def require_ready(self) -> None:
        if self.draining:
            raise self._shutting_down()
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

    async def plan(
        self,
        request: PlanRequest,
        plan_id: str,
        disconnected: Callable[[], Awaitable[None]],
        *,
        on_start: Optional[Callable[[], None]] = None,
        on_event: Optional[Callable[[str, dict], None]] = None,
    ) -> PlanResponse:
        """One plan call. ``disconnected``: returns once the caller's connection is gone. ``on_start``: called once
        the call is admitted and its images decoded, as it goes to the planner (a stream begins there: what fails
        before is an HTTP error); ``on_event``: the planner's trace events, called on the planner's thread."""
        arrival = time.perf_counter()
        call = _Call(deadline=time.monotonic() + self.config.request_timeout_s)
        worker = self.worker(request.planner)
        if request.mode == "oracle" and worker.info.kind != "model":
            raise ApiError(422, "invalid_request", f"mode: planner {worker.planner.name!r} ({worker.info.kind}) has no "
                           "visual thoughts; mode 'oracle' needs a model planner", field="mode")
        worker.admit()  # before anything costly: a refused call never decodes its images
        watchers = [asyncio.ensure_future(disconnected()), asyncio.ensure_future(self._cut_off.wait())]
        try:
            try:
                image = await self._until_given_up(self._decode(request.image, "image"), call, watchers)
                oracle_images = None
                if request.oracle_images:
                    oracle_images = [
                        await self._until_given_up(self._decode(data, f"oracle_images.{i}"), call, watchers)
                        for i, data in enumerate(request.oracle_images)
                    ]
            except BaseException:
                worker.release()  # its job never ran
                raise
            decoded = time.perf_counter()

            def job() -> _Done:
                started = time.perf_counter()
                check_deadline(call.deadline, call.cancelled)  # given up on while it waited: the worker moves on
                result = worker.planner.plan(request, image, deadline=call.deadline, cancelled=call.cancelled,
                                             oracle_images=oracle_images, on_event=on_event)
                return _Done(started, result)

            if on_start is not None:
                on_start()

            try:
                done = await self._until_given_up(asyncio.wrap_future(worker.submit(job)), call, watchers)
            except (DeadlineExceeded, Cancelled):  # the planner stopped itself at its deadline
                raise self._deadline_exceeded() from None
            except PlanRequestError as exc:  # e.g. a symbolic planner could not read the goal sentence
                field = exc.field or "body"
                raise ApiError(422, exc.code, f"{field}: {exc}", field=exc.field) from None
        finally:
            for watcher in watchers:
                watcher.cancel()
            self._calls_since_trim += 1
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

    async def trim_heap(self, every_s: float) -> None:
        """Every ``every_s`` seconds in which plan calls ended, hand the heap's free pages back to the OS (in a
        thread: a trim walks every arena). Runs for the server's life (server.memory says why)."""
        while True:
            await asyncio.sleep(every_s)
            if self._calls_since_trim:
                self._calls_since_trim = 0
                await anyio.to_thread.run_sync(release_free_heap)

    def _decode(self, data: str, field: str) -> asyncio.Future:
        """Decode one of the request's images in the bounded pool."""
        return asyncio.get_running_loop().run_in_executor(self._decode_pool, decode_image, data, self.image_limits, field)

    def _deadline_exceeded(self) -> ApiError:
        return ApiError(
            504, "deadline_exceeded", f"no plan within the server's timeout of {self.config.request_timeout_s:g} s"
        )

    async def _until_given_up(self, stage: "asyncio.Future[T]", call: _Call, watchers: list[asyncio.Future]) -> T:
        """The stage's result, unless the deadline passes, the client disconnects or the drain's grace period ends
        first: then the call is cancelled (a stage still queued never starts, a running planner stops at its next
        check) and answered 504, 499 (to nobody) or 503."""
        disconnect, cut_off = watchers
        timeout = call.deadline - time.monotonic()
        done, _ = await asyncio.wait([stage, *watchers], timeout=max(0.0, timeout), return_when=asyncio.FIRST_COMPLETED)
        if stage in done:
            try:
                return stage.result()
            finally:
                # A failed stage's exception keeps this frame in its traceback; were the frame to keep the future,
                # which keeps the exception, they would form a cycle, and the planner's tensors that the traceback's
                # frames hold would wait for the next full garbage collection (minutes under load).
                del stage, done
        call.cancelled.set()
        stage.cancel()
        if disconnect in done:
            raise ApiError(CLIENT_CLOSED, "client_disconnected", "the client closed the connection")
        if cut_off in done:
            raise self._shutting_down()
        raise self._deadline_exceeded()
