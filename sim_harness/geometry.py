"""XY-projected geometry: footprints, regions, free area, and whether (and where) footprints fit.

Two measures, on purpose:
- *areas* follow the seed (appendix A.2): an object's footprint area is the area of its XY-projected bounding box,
  and a region's free area is its area minus the union of its occupants' projected boxes. These are the numbers
  for occupancy ratios and dataset annotations.
- *fitting* (``find_spot``, ``fits``, ``pack``) uses the exact XY projection of each shape (a braiser is a disk plus
  handles, a zucchini a stadium) on a grid, so that what it says fits does fit when placed: both the object and the
  occupants are dilated by half a cell diagonal, which makes the grid test conservative, plus a clearance margin.

Everything here is plain numpy on world-frame XY data; the environment builds the inputs (``KitchenEnv.footprint``,
``KitchenEnv.region``, ``KitchenEnv.occupants``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Iterable, Iterator, Literal, Optional, Sequence

import numpy as np

AREA_CELL = 0.0025  # metres; the raster for free area
FIT_CELL = 0.004  # metres; the raster for fitting
DEFAULT_MARGIN = 0.003  # metres of clearance kept between placed objects and anything else


@dataclass(frozen=True)
class Box2D:
    xmin: float
    ymin: float
    xmax: float
    ymax: float

    @property
    def area(self) -> float:
        return max(self.xmax - self.xmin, 0.0) * max(self.ymax - self.ymin, 0.0)

    @property
    def center(self) -> tuple[float, float]:
        return (self.xmin + self.xmax) / 2, (self.ymin + self.ymax) / 2

    @property
    def half(self) -> tuple[float, float]:
        return (self.xmax - self.xmin) / 2, (self.ymax - self.ymin) / 2

    def shifted(self, dx: float, dy: float) -> "Box2D":
        return Box2D(self.xmin + dx, self.ymin + dy, self.xmax + dx, self.ymax + dy)

    def grown(self, d: float) -> "Box2D":
        return Box2D(self.xmin - d, self.ymin - d, self.xmax + d, self.ymax + d)


# Exact XY shapes. ``covers`` answers "is this point within ``dilate`` of the shape" for arrays of points; boxes
# dilate in their own L-infinity norm, a superset of the Euclidean dilation, so the test stays conservative.


@dataclass(frozen=True)
class Rect:
    cx: float
    cy: float
    hx: float
    hy: float
    yaw: float = 0.0

    def covers(self, x: np.ndarray, y: np.ndarray, dilate: float) -> np.ndarray:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        dx, dy = x - self.cx, y - self.cy
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        return (np.abs(lx) <= self.hx + dilate) & (np.abs(ly) <= self.hy + dilate)

    def shifted(self, dx: float, dy: float) -> "Rect":
        return replace(self, cx=self.cx + dx, cy=self.cy + dy)

    def farthest_from(self, px: float, py: float) -> float:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return max(math.hypot(self.cx + c * a - s * b - px, self.cy + s * a + c * b - py)
                   for a in (-self.hx, self.hx) for b in (-self.hy, self.hy))


@dataclass(frozen=True)
class Disk:
    cx: float
    cy: float
    r: float

    def covers(self, x: np.ndarray, y: np.ndarray, dilate: float) -> np.ndarray:
        return (x - self.cx) ** 2 + (y - self.cy) ** 2 <= (self.r + dilate) ** 2

    def shifted(self, dx: float, dy: float) -> "Disk":
        return replace(self, cx=self.cx + dx, cy=self.cy + dy)

    def farthest_from(self, px: float, py: float) -> float:
        return math.hypot(self.cx - px, self.cy - py) + self.r


@dataclass(frozen=True)
class Stadium:
    """All points within ``r`` of the segment (x0, y0)-(x1, y1): a lying capsule seen from above."""

    x0: float
    y0: float
    x1: float
    y1: float
    r: float

    def covers(self, x: np.ndarray, y: np.ndarray, dilate: float) -> np.ndarray:
        ax, ay = self.x1 - self.x0, self.y1 - self.y0
        denom = ax * ax + ay * ay
        t = np.clip(((x - self.x0) * ax + (y - self.y0) * ay) / denom, 0.0, 1.0) if denom > 0 else 0.0
        px, py = self.x0 + t * ax, self.y0 + t * ay
        return (x - px) ** 2 + (y - py) ** 2 <= (self.r + dilate) ** 2

    def shifted(self, dx: float, dy: float) -> "Stadium":
        return replace(self, x0=self.x0 + dx, y0=self.y0 + dy, x1=self.x1 + dx, y1=self.y1 + dy)

    def farthest_from(self, px: float, py: float) -> float:
        return max(math.hypot(self.x0 - px, self.y0 - py), math.hypot(self.x1 - px, self.y1 - py)) + self.r


Shape2D = Rect | Disk | Stadium


@dataclass(frozen=True)
class Footprint:
    """An object's XY projection: its projected bounding box (for areas) and its exact shapes (for fitting)."""

    name: str
    box: Box2D
    shapes: tuple[Shape2D, ...]

    @property
    def area(self) -> float:
        """The seed's footprint: the area of the XY-projected bounding box."""
        return self.box.area

    @property
    def center(self) -> tuple[float, float]:
        return self.box.center

    def moved_to(self, x: float, y: float) -> "Footprint":
        """The same footprint with its box centre at (x, y)."""
        dx, dy = x - self.box.center[0], y - self.box.center[1]
        return Footprint(self.name, self.box.shifted(dx, dy), tuple(s.shifted(dx, dy) for s in self.shapes))

    def covers(self, x: np.ndarray, y: np.ndarray, dilate: float = 0.0) -> np.ndarray:
        out = np.zeros(np.broadcast(x, y).shape, dtype=bool)
        for s in self.shapes:
            out |= s.covers(x, y, dilate)
        return out

    def farthest_from(self, px: float, py: float) -> float:
        """The largest distance from (px, py) to any point of the exact shapes."""
        return max(s.farthest_from(px, py) for s in self.shapes)


@dataclass(frozen=True)
class Region:
    """A placement area in the world XY plane: a container's floor (box or disk) or a counter top.

    ``keep_out``: boxes inside it that placements must leave clear (the fridge door's swing, the view of the
    fridge's inside); they do not count as available area.
    """

    name: str
    shape: Literal["box", "disk"]
    box: Box2D
    floor_z: float
    keep_out: tuple[Box2D, ...] = field(default_factory=tuple)

    @property
    def area(self) -> float:
        """Available area: the region's area less its keep-out boxes (measured on the area raster)."""
        x, y = _centres(self.box, AREA_CELL)
        return float(self.contains_points(x, y, 0.0).sum()) * AREA_CELL**2

    def contains_points(self, x: np.ndarray, y: np.ndarray, erode: float) -> np.ndarray:
        if self.shape == "box":
            b = self.box
            inside = (x >= b.xmin + erode) & (x <= b.xmax - erode) & (y >= b.ymin + erode) & (y <= b.ymax - erode)
        else:
            cx, cy = self.box.center
            r = self.box.half[0] - erode
            inside = (x - cx) ** 2 + (y - cy) ** 2 <= r * r if r > 0 else np.zeros_like(x, dtype=bool)
        for k in self.keep_out:
            inside &= ~((x >= k.xmin - erode) & (x <= k.xmax + erode) & (y >= k.ymin - erode) & (y <= k.ymax + erode))
        return inside


def _centres(box: Box2D, cell: float) -> tuple[np.ndarray, np.ndarray]:
    nx = max(int(math.ceil((box.xmax - box.xmin) / cell)), 1)
    ny = max(int(math.ceil((box.ymax - box.ymin) / cell)), 1)
    xs = box.xmin + (np.arange(nx) + 0.5) * cell
    ys = box.ymin + (np.arange(ny) + 0.5) * cell
    return np.meshgrid(xs, ys, indexing="ij")


# ----------------------------------------------------------------------------------------------------------------
# Areas (projected bounding boxes, as the seed computes them)


def footprint_area(footprint: Footprint) -> float:
    return footprint.area


def covered_area(region: Region, occupants: Iterable[Footprint]) -> float:
    """Area of the region covered by the union of the occupants' projected bounding boxes."""
    x, y = _centres(region.box, AREA_CELL)
    inside = region.contains_points(x, y, 0.0)
    covered = np.zeros_like(inside)
    for fp in occupants:
        b = fp.box
        covered |= (x >= b.xmin) & (x <= b.xmax) & (y >= b.ymin) & (y <= b.ymax)
    return float((inside & covered).sum()) * AREA_CELL**2


def free_area(region: Region, occupants: Iterable[Footprint]) -> float:
    """The region's available area less what its occupants' projected bounding boxes cover."""
    return max(region.area - covered_area(region, list(occupants)), 0.0)


def occupancy_ratio(objects: Sequence[Footprint], region_free_area: float) -> float:
    """Seed §4.2: total footprint area of the task objects / available target area."""
    total = sum(fp.area for fp in objects)
    return total / region_free_area if region_free_area > 0 else math.inf


# ----------------------------------------------------------------------------------------------------------------
# Fitting (exact shapes on a conservative grid)


@dataclass
class _Grid:
    region: Region
    cell: float
    x: np.ndarray
    y: np.ndarray
    blocked: np.ndarray  # True where no part of a newly placed object may be


def _grid(region: Region, occupants: Iterable[Footprint], margin: float, cell: float) -> _Grid:
    half_diag = cell * math.sqrt(0.5)
    x, y = _centres(region.box, cell)
    blocked = ~region.contains_points(x, y, half_diag + margin)
    for fp in occupants:
        near = _box_mask(x, y, fp.box.grown(half_diag + margin))
        if near.any():
            blocked[near] |= fp.covers(x[near], y[near], half_diag + margin)
    return _Grid(region, cell, x, y, blocked)


def _box_mask(x: np.ndarray, y: np.ndarray, b: Box2D) -> np.ndarray:
    return (x >= b.xmin) & (x <= b.xmax) & (y >= b.ymin) & (y <= b.ymax)


def _kernel(footprint: Footprint, cell: float) -> tuple[np.ndarray, int, int]:
    """Cells (offsets from the cell holding the box centre) that the footprint touches, dilated by half a diagonal."""
    half_diag = cell * math.sqrt(0.5)
    hx, hy = footprint.box.half
    rx = int(math.ceil((hx + half_diag) / cell))
    ry = int(math.ceil((hy + half_diag) / cell))
    cx, cy = footprint.box.center
    ox, oy = np.meshgrid(np.arange(-rx, rx + 1) * cell + cx, np.arange(-ry, ry + 1) * cell + cy, indexing="ij")
    return footprint.covers(ox, oy, half_diag), rx, ry


def _conflicts(grid: _Grid, footprint: Footprint) -> np.ndarray:
    """conflict[i, j]: the footprint centred on cell (i, j) would touch a blocked cell (or leave the grid)."""
    kernel, rx, ry = _kernel(footprint, grid.cell)
    nx, ny = grid.blocked.shape
    padded = np.ones((nx + 2 * rx, ny + 2 * ry))
    padded[rx : rx + nx, ry : ry + ny] = grid.blocked
    shape = (padded.shape[0] + kernel.shape[0], padded.shape[1] + kernel.shape[1])
    corr = np.fft.irfft2(np.fft.rfft2(padded, shape) * np.conj(np.fft.rfft2(kernel.astype(float), shape)), shape)
    return corr[:nx, :ny] > 0.5


def _mark(grid: _Grid, footprint: Footprint, margin: float) -> None:
    half_diag = grid.cell * math.sqrt(0.5)
    near = _box_mask(grid.x, grid.y, footprint.box.grown(half_diag + margin))
    grid.blocked[near] |= footprint.covers(grid.x[near], grid.y[near], half_diag + margin)


def _best(grid: _Grid, free: np.ndarray, prefer: tuple[float, float]) -> Optional[tuple[float, float]]:
    if not free.any():
        return None
    px, py = prefer
    score = grid.x * px + grid.y * py + 1e-3 * (grid.x * -py + grid.y * px)  # push, then slide along the wall
    score = np.where(free, score, -np.inf)
    i, j = np.unravel_index(int(np.argmax(score)), score.shape)
    return float(grid.x[i, j]), float(grid.y[i, j])


def spots(
    footprint: Footprint,
    region: Region,
    occupants: Iterable[Footprint],
    margin: float = DEFAULT_MARGIN,
    cell: float = FIT_CELL,
) -> np.ndarray:
    """All box-centre positions (N, 2) on the grid where the footprint fits in the region clear of the occupants."""
    grid = _grid(region, occupants, margin, cell)
    free = ~_conflicts(grid, footprint)
    return np.c_[grid.x[free], grid.y[free]]


def find_spot(
    footprint: Footprint,
    region: Region,
    occupants: Iterable[Footprint],
    prefer: tuple[float, float] = (1.0, 0.0),
    margin: float = DEFAULT_MARGIN,
    cell: float = FIT_CELL,
) -> Optional[tuple[float, float]]:
    """A box-centre position where the footprint fits in the region clear of the occupants, pushed as far as
    possible along ``prefer`` (so the rest of the region stays in one piece); None when it fits nowhere."""
    grid = _grid(region, occupants, margin, cell)
    return _best(grid, ~_conflicts(grid, footprint), prefer)


def fits(footprint: Footprint, region: Region, occupants: Iterable[Footprint], margin: float = DEFAULT_MARGIN) -> bool:
    """Whether the footprint can be placed somewhere in the region without touching the occupants."""
    return find_spot(footprint, region, occupants, margin=margin) is not None


PREFERENCES: tuple[tuple[float, float], ...] = (
    (1.0, 0.35), (1.0, -0.35), (0.35, 1.0), (0.35, -1.0), (1.0, 0.8), (1.0, -0.8), (-1.0, 0.35), (-1.0, -0.35),
)


def packings(
    footprints: Sequence[Footprint],
    region: Region,
    occupants: Iterable[Footprint],
    margin: float = DEFAULT_MARGIN,
    preferences: Sequence[tuple[float, float]] = PREFERENCES,
    cell: float = FIT_CELL,
) -> Iterator[dict[str, tuple[float, float]]]:
    """Box-centre positions for all footprints at once, one arrangement per preference direction that fits them
    all: largest first, each pushed along the direction, so early placements leave room for later ones."""
    order = sorted(footprints, key=lambda fp: -fp.area)
    base = _grid(region, occupants, margin, cell)
    seen: list[dict[str, tuple[float, float]]] = []
    for prefer in preferences:
        grid = _Grid(region, cell, base.x, base.y, base.blocked.copy())
        spots: dict[str, tuple[float, float]] = {}
        for fp in order:
            spot = _best(grid, ~_conflicts(grid, fp), prefer)
            if spot is None:
                break
            spots[fp.name] = spot
            _mark(grid, fp.moved_to(*spot), margin)
        if len(spots) == len(order) and spots not in seen:
            seen.append(spots)
            yield spots


def pack(
    footprints: Sequence[Footprint],
    region: Region,
    occupants: Iterable[Footprint],
    margin: float = DEFAULT_MARGIN,
) -> Optional[dict[str, tuple[float, float]]]:
    """The first arrangement ``packings`` finds, or None when the footprints cannot all be fitted."""
    return next(packings(footprints, region, occupants, margin), None)


def fit_in_disk(footprint: Footprint, cx: float, cy: float, radius: float, aim: tuple[float, float]
                ) -> Optional[tuple[float, float]]:
    """The box-centre position nearest ``aim`` on the segment from ``aim`` to the disk's centre at which the
    footprint's exact shapes lie inside the disk (cx, cy, radius); None when it fits nowhere on it."""
    def fits_at(t: float) -> bool:
        x, y = aim[0] + t * (cx - aim[0]), aim[1] + t * (cy - aim[1])
        return footprint.moved_to(x, y).farthest_from(cx, cy) <= radius

    if fits_at(0.0):
        return aim
    if not fits_at(1.0):
        return None
    lo, hi = 0.0, 1.0  # moving towards the centre only brings every point of the footprint nearer to it
    for _ in range(30):
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if fits_at(mid) else (mid, hi)
    return aim[0] + hi * (cx - aim[0]), aim[1] + hi * (cy - aim[1])


# ----------------------------------------------------------------------------------------------------------------
# Support: where an object touches what holds it up, and how far its centre of mass is inside that


def convex_hull(points: np.ndarray) -> np.ndarray:
    """The convex hull (counter-clockwise, no repeated or collinear vertices) of (N, 2) points: (M, 2), M <= N;
    one point or a segment's two ends when the points do not span an area."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    pts = pts[np.lexsort((pts[:, 1], pts[:, 0]))]  # sorted by x, then y (np.unique(axis=0) is several times slower)
    pts = pts[np.r_[True, np.any(pts[1:] != pts[:-1], axis=1)]] if len(pts) else pts
    if len(pts) <= 2:
        return pts
    # A hull vertex is the lowest or the highest point of its x: keep those (contacts come in grid columns).
    first = np.r_[True, pts[1:, 0] != pts[:-1, 0]]
    last = np.r_[pts[1:, 0] != pts[:-1, 0], True]
    candidates = [tuple(q) for q in pts[first | last].tolist()]

    def chain(seq: list) -> list:
        out: list = []
        for qx, qy in seq:
            while len(out) >= 2 and ((out[-1][0] - out[-2][0]) * (qy - out[-2][1])
                                     - (out[-1][1] - out[-2][1]) * (qx - out[-2][0])) <= 0:
                out.pop()
            out.append((qx, qy))
        return out

    lower, upper = chain(candidates), chain(candidates[::-1])
    return np.asarray(lower[:-1] + upper[:-1])


def _hull_margin(hull: np.ndarray, p: np.ndarray, radius: float) -> float:
    if len(hull) == 1:
        return radius - float(np.linalg.norm(p - hull[0]))
    a, b = hull, np.roll(hull, -1, axis=0)
    if len(hull) == 2:
        a, b = hull[:1], hull[1:]
    ab, ap = b - a, p - a
    denom = np.einsum("ij,ij->i", ab, ab)
    t = np.clip(np.einsum("ij,ij->i", ap, ab) / np.where(denom > 0, denom, 1.0), 0.0, 1.0)
    distance = float(np.min(np.linalg.norm(ap - t[:, None] * ab, axis=1)))
    inside = len(hull) >= 3 and bool(np.all(ab[:, 0] * ap[:, 1] - ab[:, 1] * ap[:, 0] >= 0))
    return radius + (distance if inside else -distance)


def support_margin(contacts: np.ndarray, point: tuple[float, float], radius: float) -> float:
    """Signed distance of ``point`` inside the support region: the convex hull of the contact points, each taken as
    a disk of ``radius`` (so a single contact or a line of contacts still has a region). Negative outside."""
    return _hull_margin(convex_hull(contacts), np.asarray(point, dtype=float), radius)


def support_depth(contacts: np.ndarray, radius: float) -> float:
    """How deep inside its own support region the region's centroid lies (a measure of the region's size)."""
    return _hull_depth(convex_hull(contacts), radius)


def _hull_depth(hull: np.ndarray, radius: float) -> float:
    return _hull_margin(hull, hull.mean(axis=0), radius)


def support_margin_and_depth(contacts: np.ndarray, point: tuple[float, float], radius: float) -> tuple[float, float]:
    """``support_margin`` and ``support_depth`` of the same contacts, their hull computed once (every simulated
    place asks for both)."""
    hull = convex_hull(contacts)
    return _hull_margin(hull, np.asarray(point, dtype=float), radius), _hull_depth(hull, radius)
