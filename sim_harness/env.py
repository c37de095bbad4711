"""KitchenEnv: one pybullet DIRECT world of a task instance, its three skills, its facts and its camera.

The world is kinematic: skills teleport bodies, and every result is checked geometrically (rays, exact signed
distances, stored interiors) instead of by stepping physics, so a step is deterministic and a failed step leaves
the state exactly as it was. State is the pose (x, y, z, yaw) of every movable object, each door's angle, what
each hand holds and what each object rests on; ``save_state``/``restore_state``/``snapshot`` round-trip it exactly.

Skills (the contract's ``Action``):
- ``open(obj)``: needs a free hand and a closed door whose swing is clear; sets the door to its open angle.
- ``pick(obj)``: needs a free hand and a movable object that is not shut inside a closed fridge; the object, with
  whatever rests on or in it, moves to the hand's spot in view (``SceneSpec.hand_anchors``).
- ``place(obj, target, u, v)``: the camera ray through (u, v) gives the world point the depth image shows there
  (held objects are out of the way); a hit on the target container's walls, rim, floor or door is taken as aiming
  at its inside: the ray is followed to the interior floor and clamped into the interior shrunk by the object's
  half extents. The object is lowered onto the highest surface under its footprint, must rest stably on a body that
  can support it, may not interpenetrate anything by more than 1 mm, and must end up on or inside ``target``.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import tempfile
from dataclasses import dataclass, field
from typing import Iterator, Optional

import numpy as np
import pybullet as p
from apivot_client.models import Action, SceneObject
from PIL import Image

from apivot_client.task_language import Fact, Goal, category

from .assets import object_urdf, scenery_urdf
from .camera import Camera
from . import geometry, physics
from .geometry import Box2D, Disk, Footprint, Rect, Region, Stadium
from .scene import (
    ObjectSpec,
    bounds_of,
    door_frame,
    door_reach,
    footprint_of,
    fridge_keep_out,
    mass_properties,
    oriented_bounds,
    underside,
)

PENETRATION_TOLERANCE = 0.001  # metres: a place that interpenetrates anything deeper than this fails
REST_GAP = 0.0005  # metres between a landed object and its support
CONTACT_TOL = 0.001  # metres: where the object's underside is this close to the surface below, it touches it
CONTACT_RADIUS = 0.002  # metres: each touching sample stands for a patch this wide
STABILITY_MARGIN = 0.008  # metres the centre of mass must lie inside the support region (half its depth if smaller)
SWEEP_RESOLUTION = 1e-4  # metres of door travel below which the door-swing check stops subdividing
COORD_RANGE = (0.0, 1000.0)  # the image frame of (u, v)
TOPPLE_TOL = 0.005  # metres: a settled body whose shapes are this far from where an upright pose puts them tipped
PARKED_Z = -50.0
_MIN_VISIBLE_PIXELS_448 = 12  # pixels an object needs in a 448 x 448 image to count as visible


@dataclass(frozen=True)
class StepResult:
    ok: bool
    reason: Optional[str] = None


@dataclass
class Observation:
    """What a planner is given: an image, the visible objects with their projected centres, facts and the goal."""

    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32, metres along the optical axis
    segmentation: np.ndarray  # (H, W) int32 pybullet body id, -1 for background
    camera: Camera
    objects: list[SceneObject]  # visible (and held) objects, centre projected, 0-1000
    constraints: list[str]  # apivot_client.task_language fact lines
    goal: str
    n_arms: int
    body_names: dict[int, str] = field(default_factory=dict)  # segmentation id -> object name

    def png(self) -> bytes:
        buf = io.BytesIO()
        Image.fromarray(self.rgb).save(buf, format="PNG")
        return buf.getvalue()

    def mask(self, name: str) -> np.ndarray:
        uids = [uid for uid, n in self.body_names.items() if n == name]
        return np.isin(self.segmentation, uids)


@dataclass(frozen=True)
class WorldState:
    poses: dict[str, tuple[float, float, float, float]]
    doors: dict[str, float]
    hands: tuple[Optional[str], ...]
    parents: dict[str, Optional[str]]


@dataclass(frozen=True)
class Hit:
    name: Optional[str]  # None: scenery (floor, wall)
    point: np.ndarray  # (3,)


def _quat(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


class KitchenEnv:
    """A task instance in its own pybullet DIRECT client. Use as a context manager or call ``close()``."""

    def __init__(self, instance, image_size: int = 448):
        self.instance = instance
        self.scene = instance.scene
        self.goal: Goal = instance.goal
        self.n_arms: int = instance.n_arms
        if len(self.scene.hand_anchors) < self.n_arms:
            raise ValueError(f"the scene has {len(self.scene.hand_anchors)} hand spots for {self.n_arms} arms")
        self.camera = Camera.from_spec(self.scene.camera, image_size, image_size)
        self._specs: dict[str, ObjectSpec] = {o.name: o for o in self.scene.objects}
        self._client = p.connect(p.DIRECT)
        self._bodies: dict[str, int] = {}
        self._names: dict[int, str] = {}
        self._scenery: Optional[int] = None  # the backsplash: unnamed, but solid
        self._build()
        self._poses = {o.name: tuple(o.pose) for o in self.scene.objects}
        self._doors = {o.name: o.door.angle for o in self.scene.objects if o.door is not None}
        self._hands: list[Optional[str]] = [None] * self.n_arms
        self._parents: dict[str, Optional[str]] = {o.name: o.parent for o in self.scene.objects}
        self._aabbs: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # per pose; dropped when a pose changes
        self._toppled: set[str] = set()  # while a settled state is judged: bodies no longer upright
        self._samples = {o.name: self._underside_samples(o) for o in self.scene.objects if o.movable}
        self._mass = {o.name: mass_properties(o) for o in self.scene.objects if o.movable}
        # A downward ray from above the lowest top of the fixed bodies (the counter's) first hits an up-facing
        # surface no lower than that top, so such a landing ray ends 5 cm under it: the same hits, at a third of the
        # cost of a ray through the counter's box to the ground. (A point on the counter's front face starts its
        # rays lower; those still go to the ground.)
        self._lowest_top = min(float(self.aabb(o.name)[1][2]) for o in self.scene.objects if not o.movable)
        self._ray_floor = self._lowest_top - 0.05

    # -- lifecycle ---------------------------------------------------------------------------------------------

    def _build(self) -> None:
        with tempfile.TemporaryDirectory(prefix="kitchen_") as tmp:
            def load(name: str, text: str, pose: tuple[float, float, float, float]) -> int:
                path = os.path.join(tmp, f"{name}.urdf")
                with open(path, "w") as fh:
                    fh.write(text)
                return p.loadURDF(path, pose[:3], _quat(pose[3]), useFixedBase=True, flags=p.URDF_USE_IMPLICIT_CYLINDER,
                                  physicsClientId=self._client)

            if self.scene.scenery:
                self._scenery = load("scenery", scenery_urdf(self.scene.scenery), (0.0, 0.0, 0.0, 0.0))
            for spec in self.scene.objects:
                uid = load(spec.name, object_urdf(spec), spec.pose)
                self._bodies[spec.name] = uid
                self._names[uid] = spec.name
                if spec.door is not None:
                    p.resetJointState(uid, 0, spec.door.angle, physicsClientId=self._client)

    def close(self) -> None:
        if self._client is not None:
            p.disconnect(physicsClientId=self._client)
            self._client = None

    def __enter__(self) -> "KitchenEnv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass

    # -- state ---------------------------------------------------------------------------------------------------

    @property
    def names(self) -> list[str]:
        return list(self._specs)

    def spec(self, name: str) -> ObjectSpec:
        return self._specs[name]

    @property
    def hands(self) -> tuple[Optional[str], ...]:
        return tuple(self._hands)

    def held(self) -> list[str]:
        """Objects in a hand and everything they carry."""
        out = []
        for h in self._hands:
            if h is not None:
                out += [h] + self.carried_by(h)
        return out

    def parent(self, name: str) -> Optional[str]:
        """The body the object rests on or in (None while held)."""
        return self._parents[name]

    def pose(self, name: str) -> tuple[float, float, float, float]:
        return self._poses[name]

    def door_angle(self, name: str) -> float:
        return self._doors[name]

    def door_open(self, name: str) -> bool:
        spec = self._specs[name]
        return spec.door is not None and self._doors[name] >= 0.25 * spec.door.open_angle

    def save_state(self) -> WorldState:
        return WorldState(dict(self._poses), dict(self._doors), tuple(self._hands), dict(self._parents))

    def restore_state(self, state: WorldState) -> None:
        for name, pose in state.poses.items():
            if self._poses[name] != pose:
                self._set_pose(name, pose)
        for name, angle in state.doors.items():
            if self._doors[name] != angle:
                self._set_door(name, angle)
        self._hands = list(state.hands)
        self._parents = dict(state.parents)

    @contextlib.contextmanager
    def snapshot(self) -> Iterator["KitchenEnv"]:
        """Everything done inside the block is undone at its end (for look-ahead and future observations)."""
        state = self.save_state()
        try:
            yield self
        finally:
            self.restore_state(state)

    def _set_pose(self, name: str, pose: tuple[float, float, float, float]) -> None:
        self._poses[name] = tuple(float(v) for v in pose)
        self._aabbs.pop(name, None)
        p.resetBasePositionAndOrientation(self._bodies[name], pose[:3], _quat(pose[3]), physicsClientId=self._client)

    def _set_door(self, name: str, angle: float) -> None:
        self._doors[name] = float(angle)
        self._aabbs.pop(name, None)
        p.resetJointState(self._bodies[name], 0, angle, physicsClientId=self._client)

    def carried_by(self, name: str) -> list[str]:
        """Everything resting on or in the object, transitively (it moves along when the object is moved)."""
        out, frontier = [], [name]
        while frontier:
            cur = frontier.pop()
            kids = [n for n, par in self._parents.items() if par == cur]
            out += kids
            frontier += kids
        return out

    # -- geometry queries ----------------------------------------------------------------------------------------

    def aabb(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Exact world AABB of the body's collision shapes, all links (pybullet's own AABBs are padded)."""
        cached = self._aabbs.get(name)
        if cached is None:
            spec = self._specs[name]
            door_frame = self._door_frame(name) if spec.door is not None else None
            lo, hi = bounds_of(spec, self._poses[name], door_frame)
            cached = self._aabbs[name] = (np.asarray(lo), np.asarray(hi))
        return cached[0].copy(), cached[1].copy()

    def interior_bounds(self, name: str) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """World box of a container's interior (for disks, the box around the disk)."""
        spec = self._specs[name]
        if spec.interior is None or name in self._toppled:
            return None
        it = spec.interior
        x, y, z, yaw = self._poses[name]
        c, s = math.cos(yaw), math.sin(yaw)
        cx = x + c * it.center[0] - s * it.center[1]
        cy = y + s * it.center[0] + c * it.center[1]
        hx, hy = it.half
        if it.shape == "box":
            hx, hy = abs(c) * hx + abs(s) * hy, abs(s) * it.half[0] + abs(c) * hy
        return np.array([cx - hx, cy - hy, z + it.floor]), np.array([cx + hx, cy + hy, z + it.top])

    def inside(self, name: str, container: str, tol: float = 0.001) -> bool:
        """Whether the object is inside the container: fully within a closed interior (the fridge), or, for an
        open-topped one, within its interior in XY, at or above its floor and with its centre below the rim."""
        if name == container:
            return False
        bounds = self.interior_bounds(container)
        if bounds is None:
            return False
        ilo, ihi = bounds
        lo, hi = self.aabb(name)
        if not (np.all(lo[:2] >= ilo[:2] - tol) and np.all(hi[:2] <= ihi[:2] + tol) and lo[2] >= ilo[2] - tol):
            return False
        if self._specs[container].interior.closed_top:
            return bool(hi[2] <= ihi[2] + tol)
        return bool((lo[2] + hi[2]) / 2 <= ihi[2])

    def container_of(self, name: str) -> Optional[str]:
        """The innermost container the object is inside, if any."""
        best, volume = None, math.inf
        for other, spec in self._specs.items():
            if spec.interior is not None and other != name and self.inside(name, other):
                lo, hi = self.interior_bounds(other)
                v = float(np.prod(hi - lo))
                if v < volume:
                    best, volume = other, v
        return best

    def shut_in(self, name: str) -> Optional[str]:
        """The closed fridge the object is shut inside, if any."""
        for other, spec in self._specs.items():
            if spec.door is not None and not self.door_open(other) and self.inside(name, other):
                return other
        return None

    def footprint(self, name: str) -> Footprint:
        """The object's XY projection at its current pose (the fridge includes its door)."""
        spec = self._specs[name]
        door_frame = self._door_frame(name) if spec.door is not None else None
        return footprint_of(spec, self._poses[name], door_frame)

    def _door_frame(self, name: str) -> tuple[float, float, float, float]:
        return door_frame(self._specs[name], self._poses[name], self._doors[name])

    def region(self, name: str) -> Region:
        """Where things go in or on ``name``: a container's interior floor, or the counter top (with the fridge
        door's swing and the view into the fridge kept clear)."""
        spec = self._specs[name]
        if spec.interior is not None:
            lo, hi = self.interior_bounds(name)
            return Region(name, spec.interior.shape, Box2D(lo[0], lo[1], hi[0], hi[1]), float(lo[2]))
        if spec.category != "counter":
            lo, hi = self.aabb(name)
            return Region(name, "box", Box2D(lo[0], lo[1], hi[0], hi[1]), float(hi[2]))
        lo, hi = self.aabb(name)
        keep_out = tuple(fridge_keep_out(s, self._poses[f], float(lo[0])) for f, s in self._specs.items()
                         if s.door is not None)
        return Region(name, "box", Box2D(lo[0], lo[1], hi[0], hi[1]), float(hi[2]), keep_out)

    def occupants(self, region_name: str) -> list[str]:
        """Objects taking up the region: inside a container, or resting directly on the counter/surface."""
        spec = self._specs[region_name]
        held = set(self.held())
        if spec.interior is not None:
            return [n for n in self._specs if n not in held and n != region_name and self.inside(n, region_name)]
        return [n for n, par in self._parents.items() if par == region_name and n not in held]

    def project(self, point) -> tuple[float, float]:
        u, v = self.camera.project(np.asarray(point, dtype=np.float64)[None])[0]
        return float(u), float(v)

    def _parked(self, names: list[str]):
        env = self

        @contextlib.contextmanager
        def cm():
            saved = {n: env._poses[n] for n in names}

            def put(n: str, dz: float) -> None:  # pybullet only: the env's poses (and cached AABBs) stay as they are
                x, y, z, yaw = saved[n]
                p.resetBasePositionAndOrientation(env._bodies[n], (x, y, z + dz), _quat(yaw),
                                                  physicsClientId=env._client)

            for n in names:
                put(n, PARKED_Z)
            try:
                yield
            finally:
                for n in names:
                    put(n, 0.0)

        return cm()

    def lift(self, u: float, v: float) -> Optional[Hit]:
        """The world point the depth image shows at normalised (u, v) (held objects out of the way)."""
        origin = self.camera.eye
        end = origin + self.camera.ray(u, v) * self.camera.far
        with self._parked(self.held()):
            uid, _, _, pos, _ = p.rayTest(origin.tolist(), end.tolist(), physicsClientId=self._client)[0]
        if uid < 0:
            return None
        return Hit(self._names.get(uid), np.asarray(pos, dtype=np.float64))

    # -- observation ----------------------------------------------------------------------------------------------

    def render(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cam = self.camera
        w, h, rgba, zbuf, seg = p.getCameraImage(
            cam.width, cam.height, cam.view_matrix, cam.projection_matrix,
            lightDirection=self.scene.camera.light_direction, shadow=0, renderer=p.ER_TINY_RENDERER,
            physicsClientId=self._client,
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)[:, :, :3].copy()
        depth = cam.depth_from_zbuffer(np.asarray(zbuf).reshape(h, w))
        return rgb, depth, np.asarray(seg, dtype=np.int32).reshape(h, w)

    def observe(self) -> Observation:
        rgb, depth, seg = self.render()
        counts = np.bincount(seg[seg >= 0].ravel(), minlength=max(self._names) + 1) if (seg >= 0).any() else []
        min_pixels = max(3, round(_MIN_VISIBLE_PIXELS_448 * seg.size / 448**2))
        held = set(self.held())
        visible = [n for n in self._specs if n in held or (self._bodies[n] < len(counts)
                                                            and counts[self._bodies[n]] >= min_pixels)]
        objects = [SceneObject(name=n, point=self.label_point(n)) for n in visible]
        return Observation(
            rgb=rgb, depth=depth, segmentation=seg, camera=self.camera, objects=objects,
            constraints=[f.line() for f in self.facts(visible)], goal=self.goal.sentence(), n_arms=self.n_arms,
            body_names=dict(self._names),
        )

    def label_point(self, name: str) -> tuple[float, float]:
        """The object's point as observations list it (0-1000): the projection of its box centre (the counter's:
        its top's centre), rounded. No rendering."""
        lo, hi = self.aabb(name)
        centre = (lo + hi) / 2
        if self._specs[name].category == "counter":
            centre[2] = hi[2]
        u, v = self.project(centre)
        return float(np.clip(round(u), 0, 1000)), float(np.clip(round(v), 0, 1000))

    def facts(self, names: Optional[list[str]] = None) -> list[Fact]:
        """Door states, then for each (given) movable object: held, inside its innermost container, or on its
        support."""
        names = self.names if names is None else names
        out = [Fact("door_open" if self.door_open(n) else "door_closed", n) for n in names if self._specs[n].door]
        hands = set(h for h in self._hands if h)
        for n in names:
            if not self._specs[n].movable:
                continue
            if n in hands:
                out.append(Fact("held", n))
            elif (c := self.container_of(n)) is not None:
                out.append(Fact("inside", n, c))
            elif self._parents[n] is not None:
                out.append(Fact("on", n, self._parents[n]))
        return out

    # -- success ---------------------------------------------------------------------------------------------------

    def success(self) -> bool:
        """The goal read from the simulator state (never from what a planner says)."""
        g = self.goal
        held = set(self.held())
        if g.family == "containment":
            return all(o not in held and self.inside(o, g.region) for o in g.objects)
        sorted_ok = self.sorted_into_containers()
        if g.family == "sorting":
            return sorted_ok
        return sorted_ok and all(c not in held and self.inside(c, g.region) for c in g.containers)

    def settled_success(self) -> tuple[bool, Optional[str]]:
        """Whether the goal holds and still holds after the scene settles under simulation (``physics.settle``),
        with why not: the goal predicate on the settled poses, every goal container (a bowl, a braiser) still
        upright. The state itself is left as it was (the world stays kinematic)."""
        if not self.success():
            return False, "the goal does not hold"
        settled = physics.settle(self.scene, self._poses, self._doors, exclude=self.held())
        before = {n: self._poses[n] for n in settled}
        with self.snapshot():
            for name, (position, quaternion) in settled.items():
                yaw = p.getEulerFromQuaternion(quaternion)[2]
                self._set_pose(name, (*position, yaw))
                lo, hi = oriented_bounds(self._specs[name], position, quaternion)
                upright_lo, upright_hi = self.aabb(name)
                if max(np.abs(lo - upright_lo).max(), np.abs(hi - upright_hi).max()) > TOPPLE_TOL:
                    self._toppled.add(name)
                self._aabbs[name] = (lo, hi)
            try:
                g = self.goal
                relevant = [n for n in (*g.objects, *g.containers) if n in settled]
                # A container on its side stores nothing, even where its box is still in the fridge.
                if self.success() and not any(n in self._toppled and self._specs[n].interior for n in relevant):
                    return True, None
                what = [f"{n} tipped over" if n in self._toppled else
                        f"{n} moved {100 * math.dist(before[n][:3], self._poses[n][:3]):.1f} cm" for n in relevant
                        if n in self._toppled or math.dist(before[n][:3], self._poses[n][:3]) > 0.002]
                return False, (f"the goal does not survive {physics.SETTLE_SECONDS:g} s of simulation"
                               + (f": {', '.join(what)}" if what else ""))
            finally:
                self._toppled.clear()

    def sorted_into_containers(self) -> bool:
        """Each food type entirely inside one container, the two types in different containers (either way)."""
        g = self.goal
        types = sorted({category(o) for o in g.objects})
        if len(types) > len(g.containers):
            return False
        for containers in (g.containers, tuple(reversed(g.containers))):
            if all(self.inside(o, containers[types.index(category(o))]) for o in g.objects):
                return True
        return False

    # -- skills ----------------------------------------------------------------------------------------------------

    def step(self, action: Action) -> StepResult:
        """Apply one skill; on failure nothing changes and the reason says why."""
        for name in (action.object, action.target):
            if name is not None and name not in self._specs:
                return StepResult(False, f"unknown object {name!r}")
        if action.op == "open":
            return self._open(action.object)
        if action.op == "pick":
            return self._pick(action.object)
        if action.target is None or action.point is None:
            return StepResult(False, "place needs a target and a point (u, v)")
        lo_uv, hi_uv = COORD_RANGE
        if not all(math.isfinite(c) and lo_uv <= c <= hi_uv for c in action.point):
            u, v = action.point
            return StepResult(False, f"point ({u:g}, {v:g}) is outside the image: u and v must be within "
                                     f"{lo_uv:g}-{hi_uv:g}")
        state = self.save_state()
        result = self._place(action.object, action.target, *action.point)
        if not result.ok:
            self.restore_state(state)
        return result

    def _free_hand(self) -> Optional[int]:
        for i, h in enumerate(self._hands):
            if h is None:
                return i
        return None

    def _hands_full(self) -> str:
        return "hand full" if self.n_arms == 1 else "hands full"

    def _open(self, name: str) -> StepResult:
        spec = self._specs[name]
        if spec.door is None:
            return StepResult(False, f"{name} has no door to open")
        if self.door_open(name):
            return StepResult(False, f"{name} door is already open")
        if self._free_hand() is None:
            return StepResult(False, f"{self._hands_full()}: open needs a free hand")
        closed = self._doors[name]
        blocker = self._swing_blocker(name, closed, spec.door.open_angle)
        if blocker is not None:
            self._set_door(name, closed)
            return StepResult(False, f"{name} door is blocked by {blocker}")
        self._set_door(name, spec.door.open_angle)
        return StepResult(True)

    def _swing_blocker(self, fridge: str, start: float, end: float) -> Optional[str]:
        """The first body the door passes through (deeper than the tolerance) anywhere on its way from ``start``
        to ``end``, checked continuously: over an angle interval every door point moves at most reach x half the
        interval from where it is at the interval's middle, so a body farther than that is clear for the whole
        interval, and an interval is split only while some body is nearer."""
        spec = self._specs[fridge]
        reach = door_reach(spec)
        fx, fy, fz, _ = self._poses[fridge]
        hinge = self._door_frame(fridge)
        door_lo = fz + min(sh.xyz[2] - sh.size[2] for sh in spec.door.shapes if sh.kind == "box" and sh.collide)
        door_hi = fz + max(sh.xyz[2] + sh.size[2] for sh in spec.door.shapes if sh.kind == "box" and sh.collide)
        held = set(self.held())
        candidates = []
        for other in self._specs:
            if other == fridge or other in held:
                continue
            lo, hi = self.aabb(other)
            near_x = max(lo[0] - hinge[0], 0.0, hinge[0] - hi[0])
            near_y = max(lo[1] - hinge[1], 0.0, hinge[1] - hi[1])
            # The door turns about a vertical axis: only bodies within its reach and its height range can be hit.
            if math.hypot(near_x, near_y) <= reach + PENETRATION_TOLERANCE and hi[2] > door_lo and lo[2] < door_hi:
                candidates.append(other)
        stack = [(start, end, candidates)]
        while stack:
            lo_a, hi_a, bodies = stack.pop()
            mid = (lo_a + hi_a) / 2
            travel = reach * abs(hi_a - lo_a) / 2
            self._set_door(fridge, mid)
            undecided = []
            for other in bodies:
                pts = p.getClosestPoints(self._bodies[fridge], self._bodies[other], travel + PENETRATION_TOLERANCE,
                                         linkIndexA=0, physicsClientId=self._client)
                if not pts:
                    continue
                distance = min(q[8] for q in pts)
                if distance < -PENETRATION_TOLERANCE:
                    return other
                if distance - travel < -PENETRATION_TOLERANCE and travel > SWEEP_RESOLUTION:
                    undecided.append(other)
            if undecided:
                stack += [(mid, hi_a, undecided), (lo_a, mid, undecided)]
        return None

    def _pick(self, name: str) -> StepResult:
        spec = self._specs[name]
        if not spec.movable:
            return StepResult(False, f"{name} cannot be picked")
        if name in self._hands:
            return StepResult(False, f"{name} is already held")
        if name in self.held():
            return StepResult(False, f"{name} is in a held object")
        hand = self._free_hand()
        if hand is None:
            return StepResult(False, self._hands_full())
        fridge = self.shut_in(name)
        if fridge is not None:
            return StepResult(False, f"{fridge} door is closed")
        lo, hi = self.aabb(name)
        anchor = np.asarray(self.scene.hand_anchors[hand])
        delta = anchor - (lo + hi) / 2
        self._shift([name] + self.carried_by(name), delta)
        self._hands[hand] = name
        self._parents[name] = None
        return StepResult(True)

    def _place(self, name: str, target: str, u: float, v: float) -> StepResult:
        if name not in self._hands:
            return StepResult(False, f"{name} is not held")
        moving = [name] + self.carried_by(name)
        if target in moving:
            return StepResult(False, f"cannot place {name} on or in {target}")
        tspec = self._specs[target]
        if tspec.door is not None and not self.door_open(target):
            return StepResult(False, f"{target} door is closed")
        hit = self.lift(u, v)
        if hit is None:
            return StepResult(False, f"point ({u:g}, {v:g}) hits nothing")
        lo, hi = self.aabb(name)
        half = (hi - lo) / 2
        height = float(hi[2] - lo[2])
        x, y = float(hit.point[0]), float(hit.point[1])
        start_z = float(hit.point[2]) + height + 0.01
        if hit.name == target and self._aimed_inside(target, hit.point):
            ilo, ihi = self.interior_bounds(target)
            origin, direction = self.camera.eye, self.camera.ray(u, v)
            if abs(direction[2]) > 1e-9:  # follow the ray through the wall down to the interior floor
                t = (ilo[2] - origin[2]) / direction[2]
                x, y = float(origin[0] + t * direction[0]), float(origin[1] + t * direction[1])
            spot = self._into_interior(name, target, x, y)
            if spot is None:
                return StepResult(False, f"{name} does not fit inside {target}")
            x, y = spot
            start_z = float(ihi[2]) - 0.001
        else:
            start_z = self._below_ceiling(hit.point, start_z)
        landing = self._land(name, x, y, start_z)
        if isinstance(landing, StepResult):
            return landing
        z_rest, support, contacts, touched = landing
        cx, cy = (lo[:2] + hi[:2]) / 2
        delta = np.array([x - cx, y - cy, z_rest + REST_GAP - lo[2]])
        self._shift(moving, delta)
        # The underside is sampled, so a curved one may sit a little high or low: close the vertical gap to the
        # surfaces it rests on by their exact signed distance (contacts facing up only, not a wall beside it).
        for _ in range(2):
            gap = self._vertical_gap(name, touched)
            if gap is None or abs(gap - REST_GAP) < 1e-4:
                break
            self._shift(moving, np.array([0.0, 0.0, REST_GAP - gap]))
        com = self.centre_of_mass(moving)
        margin, depth = geometry.support_margin_and_depth(contacts, com, CONTACT_RADIUS)
        needed = min(STABILITY_MARGIN, 0.5 * depth)
        if margin < needed:
            load = " with what it carries" if len(moving) > 1 else ""
            return StepResult(False, f"{name} would not rest stably on {support}: its centre of mass{load} is "
                                     f"{'outside' if margin < 0 else 'at the edge of'} what holds it up")
        others = [o for o in self._specs if o not in moving and o not in self.held()]
        for n in moving:
            for other in others:
                if self._penetration(n, other) is not None:
                    return StepResult(False, f"collision with {other}")
            if self._scenery is not None and self._penetration_uid(n, self._scenery) is not None:
                return StepResult(False, "collision with the wall")
        if support != target and not self.inside(name, target):
            return StepResult(False, f"{name} would land on {support}, not on or inside {target}")
        for fridge, spec in self._specs.items():
            if spec.door is not None and not self.door_open(fridge) and self.inside(name, fridge):
                return StepResult(False, f"{fridge} door is closed")
        self._hands[self._hands.index(name)] = None
        self._parents[name] = support
        return StepResult(True)

    def _aimed_inside(self, container: str, point: np.ndarray) -> bool:
        """Whether a hit on the container lies on its interior's walls, rim, floor or door (not its outer top)."""
        bounds = self.interior_bounds(container)
        if bounds is None:
            return False
        ilo, ihi = bounds
        wall = self._specs[container].interior.wall + 0.002
        return bool(np.all(point[:2] >= ilo[:2] - wall) and np.all(point[:2] <= ihi[:2] + wall)
                    and ilo[2] - wall <= point[2] <= ihi[2] + 0.001)

    def _below_ceiling(self, point: np.ndarray, start_z: float) -> float:
        up = p.rayTest((point[0], point[1], point[2] + 0.001), (point[0], point[1], start_z),
                       physicsClientId=self._client)[0]
        return start_z if up[0] < 0 else float(up[3][2]) - 0.001

    def _into_interior(self, name: str, container: str, x: float, y: float) -> Optional[tuple[float, float]]:
        """The box-centre spot nearest (x, y) at which the object lies within the container's interior in XY: its
        bounding box within a box interior, its exact shapes within a round one; None when it fits nowhere."""
        ilo, ihi = self.interior_bounds(container)
        if self._specs[container].interior.shape == "disk":
            (cx, cy), radius = (ilo[:2] + ihi[:2]) / 2, float(ihi[0] - ilo[0]) / 2
            return geometry.fit_in_disk(self.footprint(name), float(cx), float(cy), radius, (x, y))
        lo, hi = self.aabb(name)
        half = (hi - lo) / 2
        if half[0] > (ihi[0] - ilo[0]) / 2 or half[1] > (ihi[1] - ilo[1]) / 2:
            return None
        return (float(np.clip(x, ilo[0] + half[0], ihi[0] - half[0])),
                float(np.clip(y, ilo[1] + half[1], ihi[1] - half[1])))

    def _land(self, name: str, x: float, y: float, start_z: float):
        """Lower the object (box centre at x, y) from start_z until its underside meets the surfaces below.

        Returns (z of its lowest point, the body it mostly rests on, the XY points where it touches, the bodies it
        touches), or the failed StepResult: nothing below, resting on something that cannot hold it up, or on an
        open container's rim rather than its floor."""
        offsets, lift = self._samples[name]
        pts = offsets + np.array([x, y])
        starts = np.column_stack([pts, np.full(len(pts), start_z)]).tolist()
        end_z = self._ray_floor if start_z > self._lowest_top else -1.0
        ends = np.column_stack([pts, np.full(len(pts), end_z)]).tolist()
        with self._parked(self.held()):
            hits = p.rayTestBatch(starts, ends, physicsClientId=self._client)
        uids = np.array([h[0] for h in hits])
        surface = np.array([h[3][2] if h[0] >= 0 else -np.inf for h in hits])
        if not np.isfinite(surface).any():
            return StepResult(False, f"nothing under {name} to rest on")
        rest = surface - lift  # where the object's lowest point would be if it touched the surface at this sample
        z_rest = float(rest.max())
        touching = np.isfinite(rest) & (rest >= z_rest - CONTACT_TOL)
        counts: dict[Optional[str], int] = {}
        for uid in uids[touching]:
            body = self._names.get(int(uid))
            counts[body] = counts.get(body, 0) + 1
        for body in counts:
            if body is None or not self._specs[body].supports:
                return StepResult(False, f"{name} cannot rest on {body or 'the wall'}")
            interior = self._specs[body].interior
            if interior is not None and not interior.closed_top:
                floor_z = self._poses[body][2] + interior.floor
                on_body = touching & (uids == self._bodies[body])
                if np.any(surface[on_body] > floor_z + CONTACT_TOL):
                    return StepResult(False, f"{name} would rest on the rim of {body}, not on its floor")
        support = max(counts, key=lambda b: counts[b])
        return z_rest, support, pts[touching], sorted(counts)

    def _vertical_gap(self, name: str, bodies: list[str]) -> Optional[float]:
        gaps = [q[8] for b in bodies
                for q in p.getClosestPoints(self._bodies[name], self._bodies[b], 0.02, physicsClientId=self._client)
                if q[7][2] > 0.7]
        return min(gaps) if gaps else None

    def centre_of_mass(self, names: list[str]) -> tuple[float, float]:
        """The XY centre of mass of the given bodies together (an object and what it carries)."""
        total, mx, my = 0.0, 0.0, 0.0
        for n in names:
            mass, (lx, ly, _) = self._mass[n]
            px, py, _, yaw = self._poses[n]
            c, sn = math.cos(yaw), math.sin(yaw)
            total += mass
            mx += mass * (px + c * lx - sn * ly)
            my += mass * (py + sn * lx + c * ly)
        return mx / total, my / total

    def _shift(self, names: list[str], delta: np.ndarray) -> None:
        for n in names:
            px, py, pz, yaw = self._poses[n]
            self._set_pose(n, (px + delta[0], py + delta[1], pz + delta[2], yaw))

    def _distance(self, a: str, b: str, within: float) -> Optional[float]:
        pts = p.getClosestPoints(self._bodies[a], self._bodies[b], within, physicsClientId=self._client)
        return min(q[8] for q in pts) if pts else None

    def _penetration(self, a: str, b: str, link: Optional[int] = None) -> Optional[float]:
        return self._penetration_uid(a, self._bodies[b], link)

    def _penetration_uid(self, a: str, b: int, link: Optional[int] = None) -> Optional[float]:
        """The depth by which body ``a`` (or one of its links) interpenetrates body ``b``, if beyond tolerance."""
        kwargs = {} if link is None else {"linkIndexA": link}
        pts = p.getClosestPoints(self._bodies[a], b, 0.0, physicsClientId=self._client, **kwargs)
        if not pts:
            return None
        depth = min(q[8] for q in pts)
        return depth if depth < -PENETRATION_TOLERANCE else None

    def _underside_samples(self, spec: ObjectSpec, spacing: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
        """Points covering the object's footprint, relative to its box centre (at its start yaw, which it keeps),
        with the height of its underside above its lowest point at each: a grid, each shape's outline, and the
        lines a round underside rests on (a sphere's centre, a lying capsule's axis)."""
        fp = self.footprint(spec.name)
        cx, cy = fp.center
        hx, hy = fp.box.half
        nx, ny = max(int(math.ceil(2 * hx / spacing)), 1), max(int(math.ceil(2 * hy / spacing)), 1)
        gx, gy = np.meshgrid(np.linspace(-hx, hx, nx + 1) * 0.98 + cx, np.linspace(-hy, hy, ny + 1) * 0.98 + cy,
                             indexing="ij")
        pts = [np.c_[gx.ravel(), gy.ravel()], [[cx, cy]]]
        for shape in fp.shapes:
            pts.append(_outline_and_axis(shape, spacing))
        pts = np.vstack(pts)
        pts = pts[fp.covers(pts[:, 0], pts[:, 1])]
        px, py, _, yaw = spec.pose
        c, s = math.cos(yaw), math.sin(yaw)
        bx, by = c * (pts[:, 0] - px) + s * (pts[:, 1] - py), -s * (pts[:, 0] - px) + c * (pts[:, 1] - py)
        lift = underside(spec, bx, by)
        keep = np.isfinite(lift)
        return pts[keep] - np.array([cx, cy]), lift[keep]


def _outline_and_axis(shape, spacing: float) -> np.ndarray:
    """Sample points along a planar shape's outline (just inside it) and, for round undersides, where it is lowest."""
    if isinstance(shape, Disk):
        n = max(int(math.ceil(2 * math.pi * shape.r / spacing)), 8)
        a = np.linspace(0, 2 * math.pi, n, endpoint=False)
        ring = np.c_[shape.cx + 0.98 * shape.r * np.cos(a), shape.cy + 0.98 * shape.r * np.sin(a)]
        return np.vstack([ring, [[shape.cx, shape.cy]]])
    if isinstance(shape, Stadium):
        n = max(int(math.ceil(math.dist((shape.x0, shape.y0), (shape.x1, shape.y1)) / (spacing / 2))), 1)
        t = np.linspace(0.0, 1.0, n + 1)
        return np.c_[shape.x0 + t * (shape.x1 - shape.x0), shape.y0 + t * (shape.y1 - shape.y0)]
    c, s = math.cos(shape.yaw), math.sin(shape.yaw)
    out = []
    for a, b in ((1, 1), (1, -1), (-1, -1), (-1, 1)):
        la, lb = 0.98 * a * shape.hx, 0.98 * b * shape.hy
        out.append((shape.cx + c * la - s * lb, shape.cy + s * la + c * lb))
    return np.asarray(out)
