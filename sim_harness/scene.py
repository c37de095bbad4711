"""The scene description: plain, JSON-serialisable specs of every body, from which a world is rebuilt exactly.

Everything is built from primitives (box, cylinder, sphere, capsule). Each movable object's frame has its origin at
the centre of its footprint with z = 0 at its lowest point, so an object's pose z is the height it rests at and
only yaw rotations occur. Containers (bowls, braisers, the minifridge) carry their ``Interior``: the space that
counts as "inside" them, stored when the geometry is generated rather than guessed from AABBs later.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Literal, Optional

import numpy as np

from .geometry import Box2D, Disk, Footprint, Rect, Shape2D, Stadium

Vec3 = tuple[float, float, float]
RGBA = tuple[float, float, float, float]

FOOD_TYPES: tuple[str, ...] = ("zucchini", "tomato", "carrot", "potato", "eggplant", "lemon")
# Categories an object may rest on. Food is round and cannot hold anything up; nor can mugs, jars, cans, bottles.
SUPPORT_CATEGORIES = frozenset({"counter", "minifridge", "bowl", "braiser", "box", "carton"})
CONTAINER_CATEGORIES = frozenset({"minifridge", "bowl", "braiser"})
FIXED_CATEGORIES = frozenset({"counter", "minifridge"})


@dataclass(frozen=True)
class Primitive:
    """One shape of a body, in the body's (or door link's) frame.

    ``size``: box -> half extents (hx, hy, hz); cylinder -> (radius, length); sphere -> (radius,);
    capsule -> (radius, length of the straight part). Cylinders stand upright; a capsule either stands upright
    (rpy 0) or lies along its local x axis (pitch pi/2). Boxes turn about z only.
    """

    kind: Literal["box", "cylinder", "sphere", "capsule"]
    size: tuple[float, ...]
    xyz: Vec3 = (0.0, 0.0, 0.0)
    yaw: float = 0.0
    lying: bool = False  # capsule along local x
    rgba: Optional[RGBA] = None  # None: the body's colour
    collide: bool = True  # False: a visual-only detail (a stem, a label)


@dataclass(frozen=True)
class Interior:
    """The inside of a container in its own frame: a box (fridge) or a disk (bowl, braiser), floor to top."""

    shape: Literal["box", "disk"]
    center: tuple[float, float]
    half: tuple[float, float]  # box: half extents in x, y; disk: (radius, radius)
    floor: float  # z of the floor's top surface
    top: float  # z of the ceiling (closed top) or the rim (open top)
    closed_top: bool  # the fridge has a ceiling; bowls and braisers are open-topped
    wall: float  # wall thickness around it (hits on walls within this band count as aimed inside)


@dataclass(frozen=True)
class Door:
    """A revolute door (its own link) about a vertical hinge axis at ``hinge`` in the body frame."""

    shapes: tuple[Primitive, ...]  # in the door link's frame, whose origin is the hinge
    hinge: Vec3
    axis_sign: float  # +1: opening turns about +z, -1: about -z (chosen so the door swings outwards)
    open_angle: float  # radians; the angle `open` sets
    angle: float  # initial angle (0 = closed)
    rgba: RGBA = (0.8, 0.8, 0.8, 1.0)

    @property
    def is_open_at_start(self) -> bool:
        return self.angle >= 0.25 * self.open_angle


@dataclass(frozen=True)
class ObjectSpec:
    name: str
    category: str
    shapes: tuple[Primitive, ...]
    rgba: RGBA
    pose: tuple[float, float, float, float]  # x, y, z, yaw (world)
    parent: Optional[str] = None  # the body it rests on or in at start
    interior: Optional[Interior] = None
    door: Optional[Door] = None

    @property
    def movable(self) -> bool:
        return self.category not in FIXED_CATEGORIES

    @property
    def supports(self) -> bool:
        return self.category in SUPPORT_CATEGORIES

    @property
    def height(self) -> float:
        return max(_shape_top(s) for s in self.shapes if s.collide)


@dataclass(frozen=True)
class CameraSpec:
    eye: Vec3
    target: Vec3
    fov_deg: float  # vertical field of view
    near: float = 0.05
    far: float = 6.0
    light_direction: Vec3 = (1.0, 0.5, 2.0)


@dataclass(frozen=True)
class SceneSpec:
    """A whole scene: scenery, the named objects, the camera and where held objects are shown (one spot per hand)."""

    objects: tuple[ObjectSpec, ...]
    camera: CameraSpec
    hand_anchors: tuple[Vec3, ...]
    scenery: tuple[Primitive, ...] = field(default_factory=tuple)  # floor and wall: drawn, never named

    def object(self, name: str) -> ObjectSpec:
        for obj in self.objects:
            if obj.name == name:
                return obj
        raise KeyError(name)

    @property
    def names(self) -> list[str]:
        return [o.name for o in self.objects]

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(data: dict) -> "SceneSpec":
        def prim(d: dict) -> Primitive:
            return Primitive(
                kind=d["kind"], size=tuple(d["size"]), xyz=tuple(d["xyz"]), yaw=d["yaw"], lying=d["lying"],
                rgba=None if d["rgba"] is None else tuple(d["rgba"]), collide=d["collide"],
            )

        def obj(d: dict) -> ObjectSpec:
            interior = d["interior"]
            door = d["door"]
            return ObjectSpec(
                name=d["name"], category=d["category"], shapes=tuple(prim(s) for s in d["shapes"]),
                rgba=tuple(d["rgba"]), pose=tuple(d["pose"]), parent=d["parent"],
                interior=None if interior is None else Interior(
                    shape=interior["shape"], center=tuple(interior["center"]), half=tuple(interior["half"]),
                    floor=interior["floor"], top=interior["top"], closed_top=interior["closed_top"],
                    wall=interior["wall"],
                ),
                door=None if door is None else Door(
                    shapes=tuple(prim(s) for s in door["shapes"]), hinge=tuple(door["hinge"]),
                    axis_sign=door["axis_sign"], open_angle=door["open_angle"], angle=door["angle"],
                    rgba=tuple(door["rgba"]),
                ),
            )

        cam = data["camera"]
        return SceneSpec(
            objects=tuple(obj(o) for o in data["objects"]),
            camera=CameraSpec(
                eye=tuple(cam["eye"]), target=tuple(cam["target"]), fov_deg=cam["fov_deg"], near=cam["near"],
                far=cam["far"], light_direction=tuple(cam["light_direction"]),
            ),
            hand_anchors=tuple(tuple(a) for a in data["hand_anchors"]),
            scenery=tuple(prim(s) for s in data["scenery"]),
        )


def _shape_top(s: Primitive) -> float:
    z = s.xyz[2]
    if s.kind == "box":
        return z + s.size[2]
    if s.kind == "cylinder":
        return z + s.size[1] / 2
    if s.kind == "sphere":
        return z + s.size[0]
    radius, length = s.size
    return z + radius + (0.0 if s.lying else length / 2)


# ----------------------------------------------------------------------------------------------------------------
# Builders: the geometry of each category, from a few size parameters.


def counter(name: str, width: float, depth: float, height: float, rgba: RGBA) -> ObjectSpec:
    """A counter block whose top surface is at ``height``; x runs from 0 (front) to depth, y is centred."""
    top = Primitive("box", (depth / 2, width / 2, height / 2), (0.0, 0.0, -height / 2))
    return ObjectSpec(name, "counter", (top,), rgba, (depth / 2, 0.0, height, 0.0))


def minifridge(
    name: str,
    width: float,
    depth: float,
    height: float,
    pose: tuple[float, float, float, float],
    hinge_side: int,
    door_open: bool,
    rgba: RGBA,
    wall: float = 0.015,
    door_thickness: float = 0.02,
) -> ObjectSpec:
    """A box cabinet open at its front (-x) face, with a door hinged on the ``hinge_side`` (+1: +y) front edge."""
    hx, hy = depth / 2, width / 2
    shapes = (
        Primitive("box", (hx, hy, wall / 2), (0.0, 0.0, wall / 2)),  # floor
        Primitive("box", (hx, hy, wall / 2), (0.0, 0.0, height - wall / 2)),  # ceiling
        Primitive("box", (hx, wall / 2, height / 2), (0.0, hy - wall / 2, height / 2)),  # side +y
        Primitive("box", (hx, wall / 2, height / 2), (0.0, -hy + wall / 2, height / 2)),  # side -y
        Primitive("box", (wall / 2, hy, height / 2), (hx - wall / 2, 0.0, height / 2)),  # back
    )
    gap = 0.002
    hinge = (-hx - door_thickness / 2 - gap, hinge_side * hy, 0.0)
    # In the door frame the slab runs from the hinge towards the other side (-hinge_side * y).
    door_shapes = (
        Primitive("box", (door_thickness / 2, hy, height / 2 - gap), (0.0, -hinge_side * hy, height / 2)),
        Primitive(
            "box", (0.012, 0.012, height * 0.3), (-door_thickness / 2 - 0.012, -hinge_side * (2 * hy - 0.05),
                                                   height * 0.5), rgba=(0.25, 0.25, 0.27, 1.0),
        ),
    )
    open_angle = math.radians(105.0)
    door = Door(
        shapes=door_shapes, hinge=hinge, axis_sign=-float(hinge_side), open_angle=open_angle,
        angle=open_angle if door_open else 0.0, rgba=rgba,
    )
    interior = Interior(
        shape="box", center=(-wall / 2, 0.0), half=(hx - wall / 2, hy - wall), floor=wall, top=height - wall,
        closed_top=True, wall=max(wall, door_thickness + gap),
    )
    return ObjectSpec(name, "minifridge", shapes, rgba, pose, interior=interior, door=door)


def _ring(radius_out: float, thickness: float, height: float, z0: float, staves: int) -> list[Primitive]:
    """Thin box staves around a circle: a wall that things can sit inside, unlike a solid cylinder."""
    r_mid = radius_out - thickness / 2
    half_width = radius_out * math.tan(math.pi / staves) * 1.02
    out = []
    for k in range(staves):
        a = 2 * math.pi * k / staves
        out.append(
            Primitive("box", (thickness / 2, half_width, height / 2), (r_mid * math.cos(a), r_mid * math.sin(a),
                                                                        z0 + height / 2), yaw=a)
        )
    return out


def open_container(
    name: str,
    category: Literal["bowl", "braiser"],
    radius: float,
    height: float,
    pose: tuple[float, float, float, float],
    rgba: RGBA,
    parent: Optional[str] = None,
    thickness: float = 0.006,
    floor: float = 0.008,
) -> ObjectSpec:
    """A bowl or a braiser: a floor disk and a ring of staves (braisers add two side handles)."""
    staves = 14 if category == "bowl" else 20
    shapes = [Primitive("cylinder", (radius - thickness / 2, floor), (0.0, 0.0, floor / 2))]
    shapes += _ring(radius, thickness, height - floor, floor, staves)
    if category == "braiser":
        for side in (1, -1):
            shapes.append(Primitive("box", (0.018, 0.03, 0.008), (0.0, side * (radius + 0.016), height - 0.016),
                                    yaw=math.pi / 2))
    # The inscribed radius of the stave polygon is what an object inside can use.
    inner = (radius - thickness) * math.cos(math.pi / staves)
    interior = Interior(shape="disk", center=(0.0, 0.0), half=(inner, inner), floor=floor, top=height,
                        closed_top=False, wall=thickness + 0.002)
    return ObjectSpec(name, category, tuple(shapes), rgba, pose, parent=parent, interior=interior)


def food(
    name: str, food_type: str, size: tuple[float, float], pose: tuple[float, float, float, float], rgba: RGBA,
    parent: Optional[str] = None,
) -> ObjectSpec:
    """Food from primitives. ``size`` is (radius, total length) for elongated types, (radius, radius) for round."""
    radius, length = size
    green = (0.2, 0.5, 0.15, 1.0)
    if food_type in ("tomato", "lemon"):
        shapes = [Primitive("sphere", (radius,), (0.0, 0.0, radius))]
        if food_type == "tomato":
            shapes.append(Primitive("cylinder", (radius * 0.25, radius * 0.3), (0.0, 0.0, 2 * radius), rgba=green,
                                    collide=False))
    else:
        straight = max(length - 2 * radius, 0.001)
        shapes = [Primitive("capsule", (radius, straight), (0.0, 0.0, radius), lying=True)]
        if food_type in ("zucchini", "eggplant", "carrot"):
            tip = straight / 2 + radius * 0.8
            shapes.append(Primitive("cylinder", (radius * 0.35, radius * 0.5), (-tip, 0.0, radius * 1.6),
                                    rgba=green, collide=False))
    return ObjectSpec(name, food_type, tuple(shapes), rgba, pose, parent=parent)


def distractor(
    name: str, category: str, size: tuple[float, float, float], pose: tuple[float, float, float, float],
    rgba: RGBA, parent: Optional[str] = None,
) -> ObjectSpec:
    """Non-task objects: box, carton (box-shaped), mug, jar, can, bottle. ``size`` is (x, y, z) extents."""
    sx, sy, sz = size
    if category in ("box", "carton"):
        shapes = [Primitive("box", (sx / 2, sy / 2, sz / 2), (0.0, 0.0, sz / 2))]
    elif category == "mug":
        r = sy / 2
        shapes = [
            Primitive("cylinder", (r, sz), (0.0, 0.0, sz / 2)),
            Primitive("box", ((sx - 2 * r) / 2, 0.006, sz * 0.3), (r + (sx - 2 * r) / 2, 0.0, sz * 0.5)),
        ]
    elif category == "bottle":
        r = sx / 2
        shapes = [
            Primitive("cylinder", (r, sz * 0.65), (0.0, 0.0, sz * 0.325)),
            Primitive("cylinder", (r * 0.4, sz * 0.35), (0.0, 0.0, sz * 0.825)),
        ]
    elif category == "jar":
        r = sx / 2
        shapes = [
            Primitive("cylinder", (r, sz * 0.85), (0.0, 0.0, sz * 0.425)),
            Primitive("cylinder", (r * 1.04, sz * 0.15), (0.0, 0.0, sz * 0.925), rgba=(0.75, 0.7, 0.2, 1.0)),
        ]
    elif category == "can":
        shapes = [Primitive("cylinder", (sx / 2, sz), (0.0, 0.0, sz / 2))]
    else:
        raise ValueError(f"unknown distractor category {category!r}")
    return ObjectSpec(name, category, tuple(shapes), rgba, pose, parent=parent)


# ----------------------------------------------------------------------------------------------------------------
# XY projections of specs (no simulator needed: scene sampling uses them before a world exists)


def planar_shape(s: Primitive, pose: tuple[float, float, float, float]) -> Shape2D:
    """The exact XY projection of one primitive of a body at ``pose`` (x, y, z, yaw)."""
    x, y, _, yaw = pose
    c, sn = math.cos(yaw), math.sin(yaw)
    px, py = x + c * s.xyz[0] - sn * s.xyz[1], y + sn * s.xyz[0] + c * s.xyz[1]
    if s.kind == "box":
        return Rect(px, py, s.size[0], s.size[1], yaw + s.yaw)
    if s.kind == "capsule" and s.lying:
        a = yaw + s.yaw
        h = s.size[1] / 2
        return Stadium(px - h * math.cos(a), py - h * math.sin(a), px + h * math.cos(a), py + h * math.sin(a),
                       s.size[0])
    return Disk(px, py, s.size[0])


def _shape_box(shape: Shape2D) -> Box2D:
    if isinstance(shape, Rect):
        c, s = abs(math.cos(shape.yaw)), abs(math.sin(shape.yaw))
        hx, hy = c * shape.hx + s * shape.hy, s * shape.hx + c * shape.hy
        return Box2D(shape.cx - hx, shape.cy - hy, shape.cx + hx, shape.cy + hy)
    if isinstance(shape, Disk):
        return Box2D(shape.cx - shape.r, shape.cy - shape.r, shape.cx + shape.r, shape.cy + shape.r)
    return Box2D(min(shape.x0, shape.x1) - shape.r, min(shape.y0, shape.y1) - shape.r,
                 max(shape.x0, shape.x1) + shape.r, max(shape.y0, shape.y1) + shape.r)


def footprint_of(
    spec: ObjectSpec,
    pose: Optional[tuple[float, float, float, float]] = None,
    door_frame: Optional[tuple[float, float, float, float]] = None,
) -> Footprint:
    """An object's footprint at ``pose`` (default: its start pose); ``door_frame`` adds a door's slab and handle."""
    shapes = [planar_shape(s, pose or spec.pose) for s in spec.shapes if s.collide]
    if spec.door is not None and door_frame is not None:
        shapes += [planar_shape(s, door_frame) for s in spec.door.shapes if s.collide]
    boxes = [_shape_box(s) for s in shapes]
    box = Box2D(min(b.xmin for b in boxes), min(b.ymin for b in boxes), max(b.xmax for b in boxes),
                max(b.ymax for b in boxes))
    return Footprint(spec.name, box, tuple(shapes))


def _shape_z(s: Primitive) -> tuple[float, float]:
    z = s.xyz[2]
    if s.kind == "box":
        h = s.size[2]
    elif s.kind == "cylinder":
        h = s.size[1] / 2
    elif s.kind == "sphere" or s.lying:
        h = s.size[0]
    else:
        h = s.size[0] + s.size[1] / 2
    return z - h, z + h


def bounds_of(
    spec: ObjectSpec,
    pose: tuple[float, float, float, float],
    door_frame: Optional[tuple[float, float, float, float]] = None,
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """The exact world AABB of the body's collision shapes (all links) at ``pose``."""
    parts = [(s, pose) for s in spec.shapes if s.collide]
    if spec.door is not None and door_frame is not None:
        parts += [(s, door_frame) for s in spec.door.shapes if s.collide]
    lo, hi = [math.inf] * 3, [-math.inf] * 3
    for s, frame in parts:
        b = _shape_box(planar_shape(s, frame))
        z0, z1 = _shape_z(s)
        for i, (a, c) in enumerate(((b.xmin, b.xmax), (b.ymin, b.ymax), (z0 + frame[2], z1 + frame[2]))):
            lo[i], hi[i] = min(lo[i], a), max(hi[i], c)
    return tuple(lo), tuple(hi)


def shape_area(spec: ObjectSpec) -> float:
    """The true area of the object's XY projection (its shapes assumed not to overlap)."""
    total = 0.0
    for s in spec.shapes:
        if not s.collide:
            continue
        if s.kind == "capsule" and s.lying:
            total += math.pi * s.size[0] ** 2 + 2 * s.size[0] * s.size[1]
        elif s.kind == "box":
            total += 4 * s.size[0] * s.size[1]
        else:
            total += math.pi * s.size[0] ** 2
    return total


def longest_extent(spec: ObjectSpec) -> float:
    """The object's longest horizontal extent (its length lying down, its diameter when round)."""
    fp = footprint_of(spec, (0.0, 0.0, 0.0, 0.0))
    longest = 0.0
    for s in fp.shapes:
        if isinstance(s, Stadium):
            longest = max(longest, math.dist((s.x0, s.y0), (s.x1, s.y1)) + 2 * s.r)
        elif isinstance(s, Disk):
            longest = max(longest, 2 * s.r)
        else:
            longest = max(longest, 2 * math.hypot(s.hx, s.hy))
    return longest


def inner_radius(spec: ObjectSpec) -> float:
    return spec.interior.half[0]


def door_frame(spec: ObjectSpec, pose: tuple[float, float, float, float], angle: float
               ) -> tuple[float, float, float, float]:
    """The door link's frame (x, y, z, yaw) for the body at ``pose`` with the door at ``angle``."""
    x, y, z, yaw = pose
    hx, hy, hz = spec.door.hinge
    c, s = math.cos(yaw), math.sin(yaw)
    return (x + c * hx - s * hy, y + s * hx + c * hy, z + hz, yaw + spec.door.axis_sign * angle)


def fridge_keep_out(spec: ObjectSpec, pose: tuple[float, float, float, float], front_x: float,
                    margin: float = 0.02) -> Box2D:
    """Counter area to leave clear around a fridge: its own footprint, its door's swept area, and the strip from
    the counter's front edge (``front_x``) to its opening, through which the camera sees inside."""
    boxes = [_shape_box(planar_shape(s, pose)) for s in spec.shapes if s.collide]
    for angle in np.linspace(0.0, spec.door.open_angle, 8):
        boxes += [_shape_box(planar_shape(s, door_frame(spec, pose, float(angle)))) for s in spec.door.shapes
                  if s.collide]
    it = spec.interior
    y0, y1 = pose[1] + it.center[1] - it.half[1], pose[1] + it.center[1] + it.half[1]
    boxes.append(Box2D(front_x, y0, pose[0] + it.center[0] - it.half[0], y1))
    return Box2D(min(b.xmin for b in boxes) - margin, min(b.ymin for b in boxes) - margin,
                 max(b.xmax for b in boxes) + margin, max(b.ymax for b in boxes) + margin)


# ----------------------------------------------------------------------------------------------------------------
# Mass properties and undersides (stability at placement, and the settling simulation)

# Density (kg/m^3) of each category's collision primitives, which are solid: a hollow mug or a filled bottle gets
# the density that gives its real mass. Bowls are ceramic and braisers cast iron (their thin walls are modelled).
DENSITY: dict[str, float] = {
    "bowl": 2300.0, "braiser": 7200.0, "zucchini": 950.0, "tomato": 950.0, "carrot": 950.0, "potato": 950.0,
    "eggplant": 950.0, "lemon": 950.0, "mug": 400.0, "bottle": 850.0, "jar": 900.0, "can": 1000.0,
    "carton": 500.0, "box": 300.0,
}


def _volume_and_centre(s: Primitive) -> tuple[float, tuple[float, float, float]]:
    if s.kind == "box":
        volume = 8 * s.size[0] * s.size[1] * s.size[2]
    elif s.kind == "cylinder":
        volume = math.pi * s.size[0] ** 2 * s.size[1]
    elif s.kind == "sphere":
        volume = 4 / 3 * math.pi * s.size[0] ** 3
    else:
        volume = 4 / 3 * math.pi * s.size[0] ** 3 + math.pi * s.size[0] ** 2 * s.size[1]
    return volume, s.xyz  # every primitive is symmetric about its own origin


def mass_properties(spec: ObjectSpec) -> tuple[float, tuple[float, float, float]]:
    """(mass in kg, centre of mass in the body frame) of a movable object, from its collision primitives."""
    density = DENSITY.get(spec.category, 1000.0)
    mass, moment = 0.0, np.zeros(3)
    for s in spec.shapes:
        if s.collide:
            volume, centre = _volume_and_centre(s)
            mass += density * volume
            moment += density * volume * np.asarray(centre)
    return mass, tuple(float(c) for c in moment / mass)


def underside(spec: ObjectSpec, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Height of the object's lowest surface above its lowest point, at body-frame points (x, y) (inf where no
    shape is above the point): 0 under a flat bottom, rising towards the rim of a sphere or a lying capsule."""
    out = np.full(np.broadcast(x, y).shape, np.inf)
    for s in spec.shapes:
        if not s.collide:
            continue
        shape = planar_shape(s, (0.0, 0.0, 0.0, 0.0))
        inside = shape.covers(x, y, 0.0)
        if not inside.any():
            continue
        z0, _ = _shape_z(s)
        if s.kind in ("box", "cylinder"):
            bottom = np.full(out.shape, z0)
        else:
            if isinstance(shape, Stadium):
                ax, ay = shape.x1 - shape.x0, shape.y1 - shape.y0
                denom = ax * ax + ay * ay
                t = np.clip(((x - shape.x0) * ax + (y - shape.y0) * ay) / denom, 0.0, 1.0) if denom > 0 else 0.0
                d2 = (x - shape.x0 - t * ax) ** 2 + (y - shape.y0 - t * ay) ** 2
            else:
                d2 = (x - shape.cx) ** 2 + (y - shape.cy) ** 2
            r = s.size[0]
            bottom = z0 + r - np.sqrt(np.clip(r * r - d2, 0.0, None))
        out = np.where(inside, np.minimum(out, bottom), out)
    return out


def oriented_bounds(spec: ObjectSpec, position: Vec3, quaternion: tuple[float, float, float, float]
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The exact world AABB of a movable body's collision shapes under any rotation (settled bodies may tilt)."""
    rot = np.asarray(_rotation(quaternion))
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for s in spec.shapes:
        if not s.collide:
            continue
        local = _rz(s.yaw) @ _ry(math.pi / 2 if s.lying else 0.0)  # the primitive's own frame in the body frame
        frame = rot @ local
        centre = rot @ np.asarray(s.xyz) + np.asarray(position)
        if s.kind == "box":
            half = np.abs(frame) @ np.asarray(s.size)
        elif s.kind == "sphere":
            half = np.full(3, s.size[0])
        else:  # cylinder or capsule: along the frame's z axis
            axis = frame[:, 2]
            r, length = s.size
            half = np.abs(axis) * length / 2
            half = half + (r * np.sqrt(np.clip(1 - axis**2, 0.0, None)) if s.kind == "cylinder" else r)
        lo, hi = np.minimum(lo, centre - half), np.maximum(hi, centre + half)
    return lo, hi


def _rotation(q: tuple[float, float, float, float]) -> list[list[float]]:
    x, y, z, w = q
    return [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def door_reach(spec: ObjectSpec) -> float:
    """The farthest any part of the door gets from its hinge axis (how far a point of it moves per radian)."""
    reach = 0.0
    for s in spec.door.shapes:
        if not s.collide:
            continue
        b = _shape_box(planar_shape(s, (0.0, 0.0, 0.0, 0.0)))
        reach = max(reach, max(math.hypot(x, y) for x in (b.xmin, b.xmax) for y in (b.ymin, b.ymax)))
    return reach
