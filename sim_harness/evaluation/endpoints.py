"""Several /plan servers behind one harness-side planner: each call goes to the least-loaded healthy one.

A cluster runs one server per GPU; the harness's workers (local processes, or other machines) share them. The
servers must host the same planner with the same checkpoint hash — the run refuses them otherwise — so which one
answers a call never changes its result (a greedy plan, or a seeded sample, is a function of the request).

Routing reads the servers' own count of admitted calls (``in_flight`` in ``GET /ready``), so the workers of a run
balance across endpoints without talking to each other; ties go round-robin from a per-process offset. A server
that fails a call (connection refused, 5xx, a full queue) leaves the rotation until its back-off has passed and
``/ready`` answers again; the call goes to another at once. Only when every endpoint is failing does the run wait,
with the same back-off and endpoint timeout as a single endpoint (``Outage``).
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, field
from typing import Any, Optional, Sequence

from .planners import Outage, PlannerConfigError

# A process that joins a run underway (a Ray worker: the driver has waited for every endpoint and checked them)
# goes on with the endpoints that answer within JOIN_READY_S; one that does not has left the rotation, as it would
# have in the driver's pool. ray_backend sets it in its workers; a run's start still needs every endpoint.
JOINING_A_RUN = False
JOIN_READY_S = 5.0


@dataclass
class Member:
    """One endpoint of the pool: its client, what it reported at the start, and when it may be tried again."""

    url: str
    client: Any  # apivot_client.PlannerClient
    planners: Any  # PlannersResponse
    version: dict
    backoff_s: float = 0.5
    retry_at: float = 0.0  # monotonic time before which the endpoint is out of the rotation
    # Its back-off: the same rule as a single endpoint's (doubling, Retry-After, 30 s cap); never a stop of its own,
    # the planner's Outage stops the run once every endpoint is out.
    outage: Outage = field(init=False)

    def __post_init__(self) -> None:
        self.outage = Outage(self.url, math.inf, self.backoff_s)

    @property
    def failures(self) -> int:
        return self.outage.failures


class EndpointPool:
    """The endpoints of one run. ``pick`` chooses where the next call goes; ``failed`` / ``answered`` report how
    it went."""

    def __init__(self, members: Sequence[Member], planner: str):
        self.members = list(members)
        self.planner = planner
        self._turn = os.getpid()  # workers of one run start their round-robin at different endpoints

    @classmethod
    def connect(cls, urls: Sequence[str], *, planner: Optional[str], api_key: Optional[str], request_timeout_s: float,
                ready_timeout_s: float, backoff_s: float) -> "EndpointPool":
        """Wait for every endpoint, check they host ``planner`` (default: the first one's default) with one
        checkpoint hash, and return the pool; PlannerConfigError naming the endpoint that cannot be used."""
        from apivot_client import PlannerClient, PlannerError

        if len(set(urls)) != len(urls):
            raise PlannerConfigError(f"--endpoint names the same server twice: {', '.join(urls)}")
        members: list[Member] = []
        gone: list[str] = []
        try:
            for url in urls:
                # The client's own 503 retries are off: retries happen in the planner, where they are counted.
                client = PlannerClient(url, api_key=api_key, timeout=request_timeout_s, max_retries=0)
                try:
                    client.wait_ready(timeout=min(ready_timeout_s, JOIN_READY_S) if JOINING_A_RUN else ready_timeout_s)
                    members.append(Member(url, client, client.planners(), client.version(), backoff_s))
                except PlannerError as exc:
                    client.close()
                    if not JOINING_A_RUN:
                        raise PlannerConfigError(f"{url} is not a usable planner server: {exc}") from exc
                    gone.append(f"{url} ({exc})")
            if not members:
                raise PlannerConfigError(f"no endpoint of the run answers: {'; '.join(gone)}")
            name = planner or members[0].planners.default
            hashes = {}
            for member in members:
                hosted = {p.name: p for p in member.planners.planners}
                if name not in hosted:
                    raise PlannerConfigError(f"{member.url} hosts no planner {name!r}; it hosts: {', '.join(hosted)}")
                hashes[member.url] = hosted[name].hash
            if len(set(hashes.values())) > 1:
                listed = "; ".join(f"{url}: {h}" for url, h in hashes.items())
                raise PlannerConfigError(f"the endpoints serve different checkpoints as {name!r} ({listed}); "
                                         "a run's calls must all reach the same weights")
        except BaseException:
            for member in members:
                member.client.close()
            raise
        return cls(members, name)

    @property
    def first(self) -> Member:
        return self.members[0]

    def _load(self, member: Member) -> Optional[int]:
        """The endpoint's admitted calls for the planner, or None when it does not answer /ready."""
        from apivot_client import PlannerError

        try:
            return member.client.readiness().in_flight.get(self.planner, 0)
        except PlannerError as exc:
            self.failed(member, exc)
            return None

    def pick(self) -> Optional[Member]:
        """The endpoint for the next call: the least loaded of those in the rotation (and of those whose back-off
        has passed, once /ready answers); None when every endpoint is out."""
        if len(self.members) == 1:  # nothing to choose: no /ready poll, the call itself tells whether it is up
            member = self.members[0]
            return member if time.monotonic() >= member.retry_at else None
        now = time.monotonic()
        candidates = [m for m in self.members if now >= m.retry_at]
        loads = [(load, m) for m in candidates if (load := self._load(m)) is not None]
        if not loads:
            return None
        least = min(load for load, _ in loads)
        tied = [m for load, m in loads if load == least]
        self._turn += 1
        return tied[self._turn % len(tied)]

    def failed(self, member: Member, exc: BaseException, retry_after: Optional[float] = None) -> None:
        """Take the endpoint out of the rotation for its back-off (at least the server's Retry-After)."""
        member.retry_at = time.monotonic() + member.outage.failed(exc, retry_after)

    def answered(self, member: Member) -> None:
        member.outage.answered()
        member.retry_at = 0.0

    def next_retry_in(self) -> float:
        """Seconds until the first endpoint's back-off ends (when every endpoint is out)."""
        return max(0.0, min(m.retry_at for m in self.members) - time.monotonic())

    def describe(self) -> list[dict[str, Any]]:
        return [{"endpoint": m.url, "planners": m.planners.model_dump(mode="json"), "version": m.version}
                for m in self.members]

    def close(self) -> None:
        for member in self.members:
            member.client.close()
