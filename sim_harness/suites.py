"""The task suites: each instance is a deterministic function of (suite, index, seed).

An instance's scene is drawn from ``numpy.random.SeedSequence((family, split, seed, index, attempt))``; different
splits therefore draw from disjoint seed streams. What the suite fixes per instance is drawn once, from
``SeedSequence((family, split, seed, index))``, before any redraw: a sorting instance's capacity regime, then the
number of goal objects (uniform over the suite's range). Every scene draw is checked by the expert planner and
redrawn (next ``attempt``) until it is solvable and has the properties its suite asks for, so only solvable
instances exist (as in the seed), and redraws cannot skew the regime mix or the object counts towards what is
easy. Counts follow the seed's appendix A.4; the long-horizon splits differ from their id splits in the object
count only, except where docs/harness.md states why.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import Callable, Literal, Optional

import numpy as np
from apivot_client.models import Action

from apivot_client.task_language import Family, Goal

from . import geometry
from .geometry import Footprint, Region
from .scene import (
    FOOD_TYPES,
    CameraSpec,
    ObjectSpec,
    Primitive,
    SceneSpec,
    counter,
    distractor,
    food,
    footprint_of,
    fridge_keep_out,
    longest_extent,
    minifridge,
    open_container,
    shape_area,
)

SortingRegime = Literal["both_valid", "one_valid"]
MAX_ATTEMPTS = 1000  # scene draws per instance; most rejected draws fail in the sampler, which is cheap


@dataclass(frozen=True)
class SuiteConfig:
    family: Family
    split: str
    n_objects: tuple[int, int]  # goal objects: bowls (containment) or food items (sorting, storing)
    complex: bool = False


SUITES: dict[str, SuiteConfig] = {
    "containment/train": SuiteConfig("containment", "train", (1, 4)),
    "containment/id": SuiteConfig("containment", "id", (1, 4)),
    "containment/long_horizon": SuiteConfig("containment", "long_horizon", (5, 7)),
    "containment/complex": SuiteConfig("containment", "complex", (1, 4), complex=True),
    "sorting/train": SuiteConfig("sorting", "train", (2, 5)),
    "sorting/id": SuiteConfig("sorting", "id", (2, 5)),
    "sorting/long_horizon": SuiteConfig("sorting", "long_horizon", (6, 10)),
    "sorting/complex": SuiteConfig("sorting", "complex", (2, 5), complex=True),
    "storing_leftovers/id": SuiteConfig("storing_leftovers", "id", (2, 5)),
}
_FAMILY_CODE = {"containment": 1, "sorting": 2, "storing_leftovers": 3}
_SPLIT_CODE = {"train": 1, "id": 2, "long_horizon": 3, "complex": 4}


@dataclass(frozen=True)
class TaskInstance:
    suite: str
    family: Family
    split: str
    index: int
    seed: int
    goal: Goal
    scene: SceneSpec  # everything needed to rebuild the world exactly
    occupancy_ratio: float  # task objects' footprint / available target area (seed §4.2)
    n_prerequisites: int  # prerequisite subgoals of the reference plan: doors opened + obstacles cleared
    sorting_regime: Optional[SortingRegime]
    reference_plan: tuple[Action, ...]  # the expert's plan from the initial state
    attempt: int = 0  # which draw of this (suite, index, seed) was the first solvable one
    n_arms: int = 1

    @property
    def scene_seed(self) -> tuple[int, ...]:
        return (_FAMILY_CODE[self.family], _SPLIT_CODE.get(self.split, 0), self.seed, self.index, self.attempt)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["goal"] = {"family": self.goal.family, "objects": list(self.goal.objects),
                     "containers": list(self.goal.containers), "region": self.goal.region}
        d["reference_plan"] = [a.model_dump() for a in self.reference_plan]
        d["scene"] = self.scene.to_dict()
        return d

    @staticmethod
    def from_dict(d: dict) -> "TaskInstance":
        g = d["goal"]
        return TaskInstance(
            suite=d["suite"], family=d["family"], split=d["split"], index=d["index"], seed=d["seed"],
            goal=Goal(g["family"], tuple(g["objects"]), tuple(g["containers"]), g["region"]),
            scene=SceneSpec.from_dict(d["scene"]), occupancy_ratio=d["occupancy_ratio"],
            n_prerequisites=d["n_prerequisites"], sorting_regime=d["sorting_regime"],
            reference_plan=tuple(Action(**a) for a in d["reference_plan"]), attempt=d["attempt"],
            n_arms=d["n_arms"],
        )


class SuiteError(ValueError):
    """An unknown suite name or a bad index/seed."""


def make_instance(suite: str, index: int, seed: int = 0) -> TaskInstance:
    """The index-th instance of a suite under a seed (deterministic; solvable by construction)."""
    if suite not in SUITES:
        raise SuiteError(f"unknown suite {suite!r}; known: {', '.join(SUITES)}")
    if index < 0 or seed < 0:
        raise SuiteError(f"index and seed must be >= 0, got index={index}, seed={seed}")
    cfg = SUITES[suite]
    from .expert import ExpertPlanner, NoPlanFound  # the expert needs the environment, which needs this module

    expert = ExpertPlanner()
    base = (_FAMILY_CODE[cfg.family], _SPLIT_CODE[cfg.split], seed, index)
    # Drawn once per instance, before any redraw, so redraws cannot skew the 50:50 regime mix or the counts.
    fixed = np.random.default_rng(np.random.SeedSequence(base))
    regime: Optional[SortingRegime] = None
    if cfg.family != "containment":
        regime = "one_valid" if fixed.random() < 0.5 else "both_valid"
    n_objects = int(fixed.integers(cfg.n_objects[0], cfg.n_objects[1] + 1))
    for attempt in range(MAX_ATTEMPTS):
        rng = np.random.default_rng(np.random.SeedSequence(base + (attempt,)))
        draft = _SAMPLERS[cfg.family](rng, cfg, n_objects, regime)
        if draft is None:
            continue
        instance = TaskInstance(
            suite=suite, family=cfg.family, split=cfg.split, index=index, seed=seed, goal=draft.goal,
            scene=draft.scene, occupancy_ratio=0.0, n_prerequisites=0, sorting_regime=draft.regime,
            reference_plan=(), attempt=attempt,
        )
        try:
            solution = expert.solve(instance)
        except NoPlanFound:
            continue
        if cfg.complex and solution.n_prerequisites < 2:
            continue
        if draft.regime is not None and solution.regime != draft.regime:
            continue
        return replace(
            instance, occupancy_ratio=solution.occupancy_ratio, n_prerequisites=solution.n_prerequisites,
            reference_plan=tuple(solution.actions),
        )
    raise SuiteError(f"no solvable instance for {suite} index {index} seed {seed} in {MAX_ATTEMPTS} draws")


def hand_built(scene: SceneSpec, goal: Goal, n_arms: int = 1) -> TaskInstance:
    """A task instance around a scene built by hand (tests, demos); its metadata is left unmeasured."""
    return TaskInstance(
        suite="custom/hand_built", family=goal.family, split="hand_built", index=0, seed=0, goal=goal, scene=scene,
        occupancy_ratio=float("nan"), n_prerequisites=0, sorting_regime=None, reference_plan=(), n_arms=n_arms,
    )


# ----------------------------------------------------------------------------------------------------------------
# Scene sampling


@dataclass
class _Draft:
    goal: Goal
    scene: SceneSpec
    regime: Optional[SortingRegime] = None


_PALETTES = {
    "counter": [(0.62, 0.46, 0.32), (0.78, 0.76, 0.72), (0.45, 0.45, 0.48), (0.86, 0.84, 0.80), (0.55, 0.38, 0.25)],
    "minifridge": [(0.92, 0.92, 0.94), (0.75, 0.77, 0.80), (0.25, 0.26, 0.28), (0.85, 0.80, 0.70)],
    "bowl": [(0.95, 0.95, 0.92), (0.30, 0.45, 0.75), (0.85, 0.55, 0.25), (0.45, 0.65, 0.45), (0.70, 0.30, 0.35),
             (0.55, 0.50, 0.70), (0.90, 0.80, 0.40)],
    "braiser": [(0.55, 0.12, 0.10), (0.15, 0.25, 0.45), (0.18, 0.18, 0.20), (0.20, 0.40, 0.30), (0.85, 0.45, 0.15)],
    "zucchini": [(0.20, 0.45, 0.15)],
    "tomato": [(0.85, 0.12, 0.08)],
    "carrot": [(0.95, 0.50, 0.10)],
    "potato": [(0.70, 0.55, 0.35)],
    "eggplant": [(0.35, 0.15, 0.40)],
    "lemon": [(0.95, 0.88, 0.20)],
    "mug": [(0.90, 0.90, 0.90), (0.20, 0.30, 0.60), (0.70, 0.20, 0.20)],
    "bottle": [(0.20, 0.55, 0.30), (0.40, 0.25, 0.15), (0.30, 0.50, 0.70)],
    "jar": [(0.80, 0.65, 0.45), (0.60, 0.20, 0.25)],
    "can": [(0.75, 0.15, 0.15), (0.75, 0.75, 0.78), (0.20, 0.35, 0.70)],
    "carton": [(0.92, 0.92, 0.95), (0.95, 0.75, 0.30), (0.40, 0.60, 0.85)],
    "box": [(0.65, 0.80, 0.90), (0.85, 0.85, 0.60), (0.55, 0.75, 0.55)],
}
# radius and total length ranges (metres) of each food type
_FOOD_SIZES = {
    "zucchini": ((0.017, 0.022), (0.12, 0.17)),
    "tomato": ((0.024, 0.032), None),
    "carrot": ((0.012, 0.016), (0.10, 0.15)),
    "potato": ((0.024, 0.030), (0.065, 0.09)),
    "eggplant": ((0.026, 0.032), (0.11, 0.15)),
    "lemon": ((0.025, 0.030), None),
}
_DISTRACTORS = ("mug", "bottle", "jar", "can", "carton", "box")


def _colour(rng: np.random.Generator, cat: str) -> tuple[float, float, float, float]:
    base = np.asarray(_PALETTES[cat][int(rng.integers(len(_PALETTES[cat])))])
    rgb = np.clip(base * rng.uniform(0.9, 1.1) + rng.normal(0, 0.02, 3), 0, 1)
    return (float(rgb[0]), float(rgb[1]), float(rgb[2]), 1.0)


class _Namer:
    def __init__(self) -> None:
        self.counts: dict[str, int] = {}

    def __call__(self, cat: str) -> str:
        self.counts[cat] = self.counts.get(cat, 0) + 1
        return f"{cat}_{self.counts[cat]}"


@dataclass
class _Layout:
    counter: ObjectSpec
    fridge: ObjectSpec
    camera: CameraSpec
    anchors: tuple[tuple[float, float, float], ...]
    scenery: tuple[Primitive, ...]
    objects: list[ObjectSpec] = field(default_factory=list)

    @property
    def top(self) -> float:
        return self.counter.pose[2]

    def spec(self) -> SceneSpec:
        return SceneSpec(tuple([self.counter, self.fridge] + self.objects), self.camera, self.anchors, self.scenery)


def _layout(rng: np.random.Generator, namer: _Namer, fridge_size: tuple[float, float, float], door_open: bool,
            wide: bool = False) -> _Layout:
    width = rng.uniform(1.35, 1.55) if wide else rng.uniform(1.2, 1.4)
    depth, height = rng.uniform(0.6, 0.7), rng.uniform(0.82, 0.95)
    bench = counter(namer("counter"), width, depth, height, _colour(rng, "counter"))
    side = int(rng.choice([-1, 1]))  # which end of the counter the fridge stands at
    fw, fd, fh = fridge_size
    fx = depth - fd / 2 - 0.02
    fy = side * (width / 2 - fw / 2 - rng.uniform(0.03, 0.09))
    fridge = minifridge(namer("minifridge"), fw, fd, fh, (fx, fy, height, 0.0), hinge_side=side,
                        door_open=door_open, rgba=_colour(rng, "minifridge"))
    fridge = replace(fridge, parent=bench.name)
    # The camera looks at the counter from the front and above, a little from the side; it backs off until the
    # counter top, the fridge and the held-object spots are all in view.
    anchors = tuple((depth * 0.78, -side * (width / 2 - 0.17 - 0.3 * k), height + 0.34) for k in range(2))
    target = np.array([depth * 0.5, side * rng.uniform(0.0, 0.05), height + 0.1])
    elevation, azimuth = math.radians(rng.uniform(38.0, 46.0)), math.radians(rng.uniform(-6.0, 6.0))
    fov = float(rng.uniform(50.0, 56.0))
    direction = np.array([-math.cos(elevation) * math.cos(azimuth), -math.cos(elevation) * math.sin(azimuth),
                          math.sin(elevation)])
    keypoints = [(x, y, height) for x in (0.0, depth) for y in (-width / 2, width / 2)]
    keypoints += [(fx + sx * fd / 2, fy + sy * fw / 2, height + fh) for sx in (-1, 1) for sy in (-1, 1)]
    keypoints += [(a[0], a[1] + dy, a[2] + dz) for a in anchors[:1] for dy in (-0.12, 0.12) for dz in (-0.08, 0.08)]
    target, distance = _frame(target, direction, fov, np.asarray(keypoints), margin=0.03)
    eye = tuple(float(c) for c in target + distance * direction)
    light = (float(rng.uniform(-0.5, 0.5)), float(rng.uniform(-0.8, 0.8)), 2.0)
    camera = CameraSpec(eye=eye, target=tuple(float(c) for c in target), fov_deg=fov, light_direction=light)
    wall_rgb = tuple(float(c) for c in np.clip(np.array([0.86, 0.85, 0.80]) * rng.uniform(0.9, 1.05), 0, 1)) + (1.0,)
    # A backsplash behind the counter, no bigger than the view needs: TinyRenderer's cost grows with the screen
    # area each triangle spans, so large scenery would halve the frame rate.
    scenery = (Primitive("box", (0.01, width / 2 + 0.5, 0.45), (depth + 0.02, 0.0, height + 0.45), rgba=wall_rgb),)
    return _Layout(bench, fridge, camera, anchors, scenery)


def _frame(target: np.ndarray, direction: np.ndarray, fov_deg: float, points: np.ndarray, margin: float
           ) -> tuple[np.ndarray, float]:
    """Aim and distance along ``direction`` at which all points are in view and centred, as close as possible."""
    forward = -direction
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    limit = math.tan(math.radians(fov_deg) / 2) * (1 - 2 * margin)

    def extent(aim: np.ndarray, distance: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rel = points - (aim + distance * direction)
        z = rel @ forward
        return z, rel @ right / z, rel @ up / z

    def fits(aim: np.ndarray, distance: float) -> bool:
        z, x, y = extent(aim, distance)
        return bool(np.all(z > 0) and np.all(np.abs(x) <= limit) and np.all(np.abs(y) <= limit))

    distance = 4.0
    for _ in range(3):
        lo, hi = 0.5, 4.0
        for _ in range(30):
            mid = (lo + hi) / 2
            lo, hi = (lo, mid) if fits(target, mid) else (mid, hi)
        distance = hi
        _, x, y = extent(target, distance)
        target = target + distance * ((x.max() + x.min()) / 2 * right + (y.max() + y.min()) / 2 * up)
    return target, distance


def _counter_region(layout: _Layout) -> Region:
    half_depth, half_width = layout.counter.shapes[0].size[:2]
    box = geometry.Box2D(0.0, -half_width, 2 * half_depth, half_width)
    keep = fridge_keep_out(layout.fridge, layout.fridge.pose, 0.0)
    return Region(layout.counter.name, "box", box, layout.top, (keep,))


def _place_on_counter(rng: np.random.Generator, layout: _Layout, spec: ObjectSpec, margin: float = 0.02
                      ) -> Optional[ObjectSpec]:
    region = _counter_region(layout)
    occupants = [footprint_of(o) for o in layout.objects if o.parent == layout.counter.name]
    fp = footprint_of(spec, (0.0, 0.0, 0.0, spec.pose[3]))
    spots = _spots(fp, region, occupants, margin)
    if len(spots) == 0:
        return None
    x, y = spots[int(rng.integers(len(spots)))]
    return _at(spec, fp, x, y, layout.top, layout.counter.name)


def _place_inside(rng: np.random.Generator, container: ObjectSpec, spec: ObjectSpec, others: list[ObjectSpec],
                  margin: float = 0.01) -> Optional[ObjectSpec]:
    region = _interior_region(container)
    cz = region.floor_z
    fp = footprint_of(spec, (0.0, 0.0, 0.0, spec.pose[3]))
    spots = _spots(fp, region, [footprint_of(o) for o in others if o.parent == container.name], margin)
    if len(spots) == 0:
        return None
    x, y = spots[int(rng.integers(len(spots)))]
    return _at(spec, fp, x, y, cz, container.name)


def _interior_region(container: ObjectSpec) -> Region:
    it = container.interior
    cx, cy, cz, _ = container.pose
    ic = (cx + it.center[0], cy + it.center[1])
    return Region(container.name, it.shape, geometry.Box2D(ic[0] - it.half[0], ic[1] - it.half[1],
                                                           ic[0] + it.half[0], ic[1] + it.half[1]), cz + it.floor)


def _fits_inside(container: ObjectSpec, items: list[ObjectSpec], occupants: list[ObjectSpec]) -> bool:
    fps = [footprint_of(o, (0.0, 0.0, 0.0, o.pose[3])) for o in items]
    return geometry.pack(fps, _interior_region(container), [footprint_of(o) for o in occupants]) is not None


def _spots(fp: Footprint, region: Region, occupants: list[Footprint], margin: float) -> np.ndarray:
    return geometry.spots(fp, region, occupants, margin, cell=0.01)


def _at(spec: ObjectSpec, fp: Footprint, x: float, y: float, z: float, parent: str) -> ObjectSpec:
    cx, cy = fp.center  # footprint computed at the origin: shift its box centre to (x, y)
    return replace(spec, pose=(float(x - cx), float(y - cy), float(z + 0.0005), spec.pose[3]), parent=parent)


def _food_spec(rng: np.random.Generator, name: str, food_type: str, scale: float = 1.0) -> ObjectSpec:
    (r_lo, r_hi), length = _FOOD_SIZES[food_type]
    r = rng.uniform(r_lo, r_hi) * scale
    total = r * 2 if length is None else rng.uniform(*length) * scale
    return food(name, food_type, (r, total), (0.0, 0.0, 0.0, float(rng.uniform(0, math.pi))), _colour(rng, food_type))


def _distractor_spec(rng: np.random.Generator, name: str, cat: str, big: bool = False) -> ObjectSpec:
    if cat == "mug":
        r, hgt = rng.uniform(0.035, 0.045), rng.uniform(0.08, 0.10)
        size = (2 * r + 0.025, 2 * r, hgt)
    elif cat == "bottle":
        r = rng.uniform(0.03, 0.04)
        size = (2 * r, 2 * r, rng.uniform(0.2, 0.26))
    elif cat == "jar":
        r = rng.uniform(0.04, 0.055)
        size = (2 * r, 2 * r, rng.uniform(0.09, 0.13))
    elif cat == "can":
        r = rng.uniform(0.032, 0.04)
        size = (2 * r, 2 * r, rng.uniform(0.1, 0.12))
    elif cat == "carton":
        s = rng.uniform(0.07, 0.09) * (1.4 if big else 1.0)
        size = (s, s, rng.uniform(0.17, 0.22))
    else:  # box: a flat food box
        size = (rng.uniform(0.1, 0.16) * (1.4 if big else 1.0), rng.uniform(0.08, 0.12) * (1.4 if big else 1.0),
                rng.uniform(0.04, 0.07))
    yaw = float(rng.uniform(0, math.pi))
    return distractor(name, cat, size, (0.0, 0.0, 0.0, yaw), _colour(rng, cat))


def _add_distractors(rng: np.random.Generator, layout: _Layout, namer: _Namer, n: int) -> bool:
    for _ in range(n):
        cat = _DISTRACTORS[int(rng.integers(len(_DISTRACTORS)))]
        spec = _place_on_counter(rng, layout, _distractor_spec(rng, namer(cat), cat))
        if spec is None:
            return False
        layout.objects.append(spec)
    return True


def _fridge_obstacles(rng: np.random.Generator, layout: _Layout, namer: _Namer, n: int, big: bool) -> bool:
    interior_height = layout.fridge.interior.top - layout.fridge.interior.floor
    for _ in range(n):
        cat = ("carton", "box", "jar")[int(rng.integers(3))]
        spec = _distractor_spec(rng, namer(cat), cat, big=big)
        if spec.height > interior_height - 0.02:
            spec = _distractor_spec(rng, spec.name, "box", big=big)
        spec = _place_inside(rng, layout.fridge, spec, layout.objects)
        if spec is None:
            return False
        layout.objects.append(spec)
    return True


def _sample_containment(rng: np.random.Generator, cfg: SuiteConfig, n: int, regime: None = None
                        ) -> Optional[_Draft]:
    namer = _Namer()
    fridge_size = (rng.uniform(0.36, 0.54), rng.uniform(0.36, 0.46), rng.uniform(0.36, 0.46))
    door_open = not cfg.complex and rng.random() > 0.35
    layout = _layout(rng, namer, fridge_size, door_open)
    interior_height = layout.fridge.interior.top - layout.fridge.interior.floor
    n_obstacles = int(rng.integers(1, 3)) if cfg.complex else int(rng.choice([0, 0, 1, 2]))
    if not _fridge_obstacles(rng, layout, namer, n_obstacles, big=cfg.complex):
        return None
    radii = [rng.uniform(0.045, 0.09) for _ in range(n)]
    heights = [rng.uniform(0.75, 1.0) for _ in range(n)]
    yaws = [float(rng.uniform(0, math.pi)) for _ in range(n)]
    names = [namer("bowl") for _ in range(n)]
    colours = [_colour(rng, "bowl") for _ in range(n)]

    def make_bowls(scale: float) -> list[ObjectSpec]:
        return [open_container(nm, "bowl", r * scale, min(r * scale * h, interior_height - 0.03),
                               (0.0, 0.0, 0.0, yaw), c) for nm, r, h, yaw, c in zip(names, radii, heights, yaws, colours)]

    scale = 1.0
    bowls = make_bowls(scale)
    if cfg.complex:  # grow the bowls until the obstacles are in the way (but an empty fridge would take them)
        obstacles = [o for o in layout.objects if o.parent == layout.fridge.name]
        while _fits_inside(layout.fridge, bowls, obstacles):
            scale *= 1.08
            bowls = make_bowls(scale)
            if scale > 2.0:
                return None
        if not _fits_inside(layout.fridge, bowls, []):
            return None
    goal_bowls = []
    for spec in bowls:
        spec = _place_on_counter(rng, layout, spec)
        if spec is None:
            return None
        layout.objects.append(spec)
        goal_bowls.append(spec.name)
    if not _add_distractors(rng, layout, namer, int(rng.integers(0, 3))):
        return None
    goal = Goal("containment", tuple(goal_bowls), region=layout.fridge.name)
    return _Draft(goal, layout.spec())


def _disk_needed(items: list[ObjectSpec]) -> float:
    """A generous inner radius for a container to take all items: items keep the yaw they lie at, so each further
    item pushes the others off centre by about half its width; and about 45 % of the floor can be filled."""
    longest = max(longest_extent(o) for o in items)
    widest = max(2 * o.shapes[0].size[0] for o in items)
    area = sum(shape_area(o) for o in items)
    return max(longest / 2 + 0.01 + 0.5 * (len(items) - 1) * widest, math.sqrt(area / (0.45 * math.pi)) + 0.005)


def _disk_impossible_below(items: list[ObjectSpec]) -> float:
    """Below this inner radius the items certainly cannot all fit (see expert.certainly_too_small)."""
    return max(max(longest_extent(o) for o in items) / 2, math.sqrt(sum(shape_area(o) for o in items) / math.pi))


def _capacities(rng: np.random.Generator, by_type: list[list[ObjectSpec]], regime: SortingRegime
                ) -> Optional[tuple[float, float]]:
    """Inner radii (small, large) of the two containers that put the food in the wanted capacity regime."""
    if regime == "both_valid":
        small = max(_disk_needed(t) for t in by_type) * rng.uniform(1.08, 1.25)
        return small, small + rng.uniform(0.015, 0.04)
    big, other = sorted(by_type, key=_disk_impossible_below, reverse=True)
    lo, hi = _disk_needed(other), _disk_impossible_below(big) * 0.97
    if lo >= hi:
        return None
    small = rng.uniform(lo, hi)
    return small, max(_disk_needed(big) * rng.uniform(1.03, 1.15), small + 0.02)


def _sample_sorting(rng: np.random.Generator, cfg: SuiteConfig, n: int, regime: SortingRegime,
                    store: bool = False) -> Optional[_Draft]:
    namer = _Namer()
    long = cfg.split == "long_horizon"
    n_a = int(rng.integers(1, n))
    types = [str(t) for t in rng.choice(FOOD_TYPES, 2, replace=False)]
    items = [_food_spec(rng, namer(types[0] if k < n_a else types[1]), types[0] if k < n_a else types[1])
             for k in range(n)]
    radii = _capacities(rng, [items[:n_a], items[n_a:]], regime)
    if radii is None:
        return None
    thickness = 0.006
    braisers = [
        open_container(namer("braiser"), "braiser", r / math.cos(math.pi / 20) + thickness, rng.uniform(0.06, 0.075),
                       (0.0, 0.0, 0.0, math.pi / 2 if store else float(rng.choice([0.0, math.pi / 2]))),
                       _colour(rng, "braiser"))
        for r in sorted(radii, key=lambda _: rng.random())
    ]
    if store:  # the fridge must take both braisers side by side
        outer = [b.interior.half[0] + 0.012 for b in braisers]
        fridge_size = (2 * sum(outer) + 0.05 + rng.uniform(0.01, 0.07),
                       max(0.38, 2 * max(outer) + 0.09 + rng.uniform(0.01, 0.05)), rng.uniform(0.32, 0.4))
        door_open = rng.random() > 0.5
    else:
        fridge_size = (rng.uniform(0.36, 0.44), rng.uniform(0.36, 0.42), rng.uniform(0.34, 0.4))
        door_open = not cfg.complex and rng.random() > 0.5
    layout = _layout(rng, namer, fridge_size, door_open, wide=long)
    for k, spec in enumerate(braisers):
        spec = _place_on_counter(rng, layout, spec, margin=0.02)
        if spec is None:
            return None
        layout.objects.append(spec)
        braisers[k] = spec
    if store and not _fridge_obstacles(rng, layout, namer, int(rng.choice([0, 0, 0, 1])), big=False):
        return None
    if cfg.complex:  # an obstacle in the middle of each braiser takes the room the food needs: clear both first
        for host in braisers:
            cat = ("mug", "jar", "can")[int(rng.integers(3))]
            region = _interior_region(host)
            r = rng.uniform(0.5, 0.62) * region.box.half[0]  # sized to the braiser, so it is in the way whatever goes in
            height = {"mug": rng.uniform(0.08, 0.10), "jar": rng.uniform(0.09, 0.13), "can": rng.uniform(0.1, 0.12)}[cat]
            size = (2 * r * 0.8 + 0.025, 2 * r * 0.8, height) if cat == "mug" else (2 * r, 2 * r, height)
            spec = distractor(namer(cat), cat, size, (0.0, 0.0, 0.0, float(rng.uniform(0, math.pi))), _colour(rng, cat))
            fp = footprint_of(spec, (0.0, 0.0, 0.0, spec.pose[3]))
            spec = _at(spec, fp, *region.box.center, region.floor_z, host.name)
            layout.objects.append(spec)
    foods = []
    for spec in items:  # every target object starts visible on the counter (seed, appendix A)
        spec = _place_on_counter(rng, layout, spec, margin=0.012)
        if spec is None:
            return None
        layout.objects.append(spec)
        foods.append(spec.name)
    if not _add_distractors(rng, layout, namer, int(rng.integers(0, 3))):
        return None
    containers = tuple(b.name for b in braisers)
    family = "storing_leftovers" if store else "sorting"
    goal = Goal(family, tuple(foods), containers, region=layout.fridge.name if store else None)
    return _Draft(goal, layout.spec(), regime)


def _sample_storing(rng: np.random.Generator, cfg: SuiteConfig, n: int, regime: SortingRegime
                    ) -> Optional[_Draft]:
    return _sample_sorting(rng, cfg, n, regime, store=True)


_SAMPLERS: dict[str, Callable[[np.random.Generator, SuiteConfig, int, Optional[SortingRegime]], Optional[_Draft]]] = {
    "containment": _sample_containment,
    "sorting": _sample_sorting,
    "storing_leftovers": _sample_storing,
}
