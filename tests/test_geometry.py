"""sim_harness.geometry on its own: exact shapes against pybullet's own ray and distance queries, areas against
closed forms, and fitting/packing results checked point by point (what it says fits does fit, with its margin)."""

from __future__ import annotations

import math
import os
import tempfile

import numpy as np
import pybullet as p
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_harness import geometry as g
from sim_harness.assets import object_urdf
from sim_harness.scene import distractor, food, footprint_of, open_container

CELL = g.FIT_CELL
AREA = g.AREA_CELL


def box_fp(name: str, cx: float, cy: float, hx: float, hy: float, yaw: float = 0.0) -> g.Footprint:
    rect = g.Rect(cx, cy, hx, hy, yaw)
    c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
    ex, ey = c * hx + s * hy, s * hx + c * hy
    return g.Footprint(name, g.Box2D(cx - ex, cy - ey, cx + ex, cy + ey), (rect,))


def disk_fp(name: str, cx: float, cy: float, r: float) -> g.Footprint:
    return g.Footprint(name, g.Box2D(cx - r, cy - r, cx + r, cy + r), (g.Disk(cx, cy, r),))


def region(xmin=0.0, ymin=0.0, xmax=0.2, ymax=0.1, shape="box", keep_out=()) -> g.Region:
    return g.Region("r", shape, g.Box2D(xmin, ymin, xmax, ymax), 0.9, tuple(keep_out))


def outline(fp: g.Footprint, n: int = 400) -> np.ndarray:
    """Points on the boundary of the exact shapes (where a neighbour would touch first)."""
    pts = []
    for s in fp.shapes:
        a = np.linspace(0, 2 * math.pi, n, endpoint=False)
        if isinstance(s, g.Disk):
            pts.append(np.c_[s.cx + s.r * np.cos(a), s.cy + s.r * np.sin(a)])
        elif isinstance(s, g.Rect):
            t = np.linspace(-1, 1, n // 4)
            local = np.vstack([np.c_[t * s.hx, np.full_like(t, s.hy)], np.c_[t * s.hx, np.full_like(t, -s.hy)],
                               np.c_[np.full_like(t, s.hx), t * s.hy], np.c_[np.full_like(t, -s.hx), t * s.hy]])
            c, sn = math.cos(s.yaw), math.sin(s.yaw)
            pts.append(np.c_[s.cx + c * local[:, 0] - sn * local[:, 1], s.cy + sn * local[:, 0] + c * local[:, 1]])
        else:
            ax, ay = s.x1 - s.x0, s.y1 - s.y0
            t = np.linspace(0, 1, n // 4)
            norm = math.hypot(ax, ay) or 1.0
            nx, ny = -ay / norm, ax / norm
            cap0 = np.c_[s.x0 + s.r * np.cos(a), s.y0 + s.r * np.sin(a)]
            cap1 = np.c_[s.x1 + s.r * np.cos(a), s.y1 + s.r * np.sin(a)]
            side = np.vstack([np.c_[s.x0 + t * ax + k * s.r * nx, s.y0 + t * ay + k * s.r * ny] for k in (1, -1)])
            pts.append(np.vstack([cap0, cap1, side]))
    all_pts = np.vstack(pts)
    return all_pts[~fp.covers(all_pts[:, 0], all_pts[:, 1], -1e-9)] if len(fp.shapes) > 1 else all_pts


def clearance(a: g.Footprint, b: g.Footprint) -> float:
    """Smallest distance between the exact shapes (0 when they overlap), by bisection on the dilation."""
    pts = outline(a)
    if b.covers(pts[:, 0], pts[:, 1]).any():
        return 0.0
    lo, hi = 0.0, 1.0
    for _ in range(40):
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if b.covers(pts[:, 0], pts[:, 1], mid).any() else (mid, hi)
    return lo


# ----------------------------------------------------------------------------------------------------------------
# Boxes and exact shapes


def test_box2d_measures():
    b = g.Box2D(0.1, -0.2, 0.4, 0.2)
    assert b.area == pytest.approx(0.12) and b.center == pytest.approx((0.25, 0.0)) and b.half == pytest.approx((0.15, 0.2))
    assert g.Box2D(0.3, 0.0, 0.1, 1.0).area == 0.0 and g.Box2D(0.0, 0.3, 1.0, 0.1).area == 0.0
    assert b.shifted(0.1, 0.2) == g.Box2D(pytest.approx(0.2), 0.0, pytest.approx(0.5), pytest.approx(0.4))
    assert b.grown(0.05) == g.Box2D(pytest.approx(0.05), pytest.approx(-0.25), pytest.approx(0.45), pytest.approx(0.25))


def test_shapes_cover_what_they_should_and_dilate():
    rect = g.Rect(0.0, 0.0, 0.1, 0.05, math.pi / 2)  # turned: long along y
    assert rect.covers(np.array([0.0, 0.04, 0.0, 0.06]), np.array([0.09, 0.0, 0.0, 0.0]), 0.0).tolist() == \
        [True, True, True, False]
    assert rect.covers(np.array(0.06), np.array(0.0), 0.011) and not rect.covers(np.array(0.06), np.array(0.0), 0.009)
    disk = g.Disk(1.0, 1.0, 0.1)
    assert disk.covers(np.array([1.0999, 1.0, 1.08]), np.array([1.0, 1.0999, 1.08]), 0.0).tolist() == [True, True, False]
    assert disk.covers(np.array(1.15), np.array(1.0), 0.051) and not disk.covers(np.array(1.15), np.array(1.0), 0.049)
    stadium = g.Stadium(0.0, 0.0, 0.2, 0.0, 0.02)
    x = np.array([-0.019, 0.1, 0.219, 0.1, 0.23, 0.1])
    y = np.array([0.0, 0.019, 0.0, 0.021, 0.0, -0.021])
    assert stadium.covers(x, y, 0.0).tolist() == [True, True, True, False, False, False]
    assert stadium.covers(np.array(0.1), np.array(0.03), 0.011) and not stadium.covers(np.array(0.1), np.array(0.03), 0.009)
    point = g.Stadium(0.0, 0.0, 0.0, 0.0, 0.02)  # a degenerate segment is a disk
    assert point.covers(np.array([0.019, 0.021]), np.array([0.0, 0.0]), 0.0).tolist() == [True, False]


def test_shapes_shift_and_measure_their_farthest_point():
    assert g.Rect(0.0, 0.0, 0.3, 0.4).shifted(1.0, 2.0) == g.Rect(1.0, 2.0, 0.3, 0.4)
    assert g.Disk(0.0, 0.0, 0.1).shifted(1.0, 2.0) == g.Disk(1.0, 2.0, 0.1)
    assert g.Stadium(0.0, 0.0, 1.0, 0.0, 0.1).shifted(1.0, 2.0) == g.Stadium(1.0, 2.0, 2.0, 2.0, 0.1)
    assert g.Rect(0.0, 0.0, 0.3, 0.4).farthest_from(0.0, 0.0) == pytest.approx(0.5)
    assert g.Rect(0.0, 0.0, 0.3, 0.4, math.pi / 2).farthest_from(0.4, 0.0) == pytest.approx(math.hypot(0.8, 0.3))
    assert g.Disk(0.3, 0.4, 0.1).farthest_from(0.0, 0.0) == pytest.approx(0.6)
    assert g.Stadium(0.0, 0.0, 1.0, 0.0, 0.1).farthest_from(0.0, 0.0) == pytest.approx(1.1)
    assert g.Stadium(0.0, 0.0, 1.0, 0.0, 0.1).farthest_from(1.0, 0.0) == pytest.approx(1.1)
    fp = g.Footprint("f", g.Box2D(-0.1, -0.1, 0.3, 0.1), (g.Disk(0.0, 0.0, 0.1), g.Rect(0.2, 0.0, 0.1, 0.05)))
    assert fp.farthest_from(0.0, 0.0) == pytest.approx(math.hypot(0.3, 0.05))
    assert fp.area == pytest.approx(0.08) and fp.center == pytest.approx((0.1, 0.0))
    moved = fp.moved_to(1.1, 2.0)
    assert moved.box == g.Box2D(pytest.approx(0.9), pytest.approx(1.9), pytest.approx(1.3), pytest.approx(2.1))
    assert moved.shapes[0] == g.Disk(pytest.approx(1.0), pytest.approx(2.0), 0.1) and moved.name == "f"
    assert g.footprint_area(fp) == pytest.approx(0.08)


def _body(client: int, spec) -> int:
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "b.urdf")
        with open(path, "w") as fh:
            fh.write(object_urdf(spec))
        return p.loadURDF(path, spec.pose[:3], (0, 0, math.sin(spec.pose[3] / 2), math.cos(spec.pose[3] / 2)),
                          useFixedBase=True, flags=p.URDF_USE_IMPLICIT_CYLINDER, physicsClientId=client)


SPECS = [
    distractor("box_1", "box", (0.14, 0.09, 0.05), (0.1, -0.05, 0.0, 0.6), (1, 1, 1, 1)),
    distractor("mug_1", "mug", (0.105, 0.08, 0.09), (0.0, 0.1, 0.0, 1.1), (1, 1, 1, 1)),
    food("zucchini_1", "zucchini", (0.02, 0.15), (-0.1, 0.0, 0.0, 2.2), (0, 1, 0, 1)),
    food("lemon_1", "lemon", (0.028, 0.056), (0.05, 0.05, 0.0, 0.0), (1, 1, 0, 1)),
    open_container("bowl_1", "bowl", 0.07, 0.05, (-0.05, -0.1, 0.0, 0.3), (1, 1, 1, 1)),
]


@pytest.mark.parametrize("spec", SPECS, ids=lambda s: s.name)
def test_footprints_are_what_pybullet_rays_hit_from_above(spec):
    """A vertical ray hits the body iff the footprint covers the point (away from a thin band at the outline)."""
    client = p.connect(p.DIRECT)
    try:
        uid = _body(client, spec)
        fp = footprint_of(spec)
        rng = np.random.default_rng(0)
        b = fp.box.grown(0.02)
        x, y = rng.uniform(b.xmin, b.xmax, 600), rng.uniform(b.ymin, b.ymax, 600)
        sure_in, sure_out = fp.covers(x, y, -0.0015), ~fp.covers(x, y, 0.0015)
        hits = p.rayTestBatch([(a, c, 1.0) for a, c in zip(x, y)], [(a, c, -1.0) for a, c in zip(x, y)],
                              physicsClientId=client)
        hit = np.array([h[0] == uid for h in hits])
        assert hit[sure_in].all() and not hit[sure_out].any()
        assert sure_in.sum() > 50 and sure_out.sum() > 50
        lo, hi = p.getAABB(uid, physicsClientId=client)  # pybullet pads its AABB: the box lies within it
        assert lo[0] <= fp.box.xmin + 1e-6 and fp.box.xmax <= hi[0] + 1e-6
    finally:
        p.disconnect(client)


# ----------------------------------------------------------------------------------------------------------------
# Regions and areas


def test_region_area_and_points_box_disk_and_keep_out():
    r = region()
    assert r.area == pytest.approx(0.02, rel=1e-9)
    keep = g.Box2D(0.0, 0.0, 0.05, 0.1)
    with_keep = region(keep_out=[keep])
    assert with_keep.area == pytest.approx(0.015, abs=AREA * 0.1)
    x = np.array([0.01, 0.06, 0.19, 0.21, 0.1])
    y = np.array([0.05, 0.05, 0.05, 0.05, 0.099])
    assert r.contains_points(x, y, 0.0).tolist() == [True, True, True, False, True]
    assert r.contains_points(x, y, 0.005).tolist() == [True, True, True, False, False]
    assert with_keep.contains_points(x, y, 0.0).tolist() == [False, True, True, False, True]
    assert with_keep.contains_points(x, y, 0.011).tolist() == [False, False, False, False, False]  # keep-out grows
    assert with_keep.contains_points(x, y, 0.009).tolist() == [False, True, True, False, False]
    disk = region(0.0, 0.0, 0.2, 0.2, shape="disk")
    assert disk.area == pytest.approx(math.pi * 0.01, rel=0.01)
    assert disk.contains_points(np.array([0.1, 0.19, 0.02]), np.array([0.1, 0.1, 0.02]), 0.0).tolist() == \
        [True, True, False]
    assert disk.contains_points(np.array([0.19]), np.array([0.1]), 0.02).tolist() == [False]
    assert not disk.contains_points(np.array([0.1]), np.array([0.1]), 0.2).any()  # eroded away entirely


def test_centres_tile_the_box():
    x, y = g._centres(g.Box2D(0.0, 0.0, 0.01, 0.02), 0.005)
    assert x.shape == (2, 4) and x[:, 0].tolist() == pytest.approx([0.0025, 0.0075])
    assert y[0].tolist() == pytest.approx([0.0025, 0.0075, 0.0125, 0.0175])
    assert g._centres(g.Box2D(0.0, 0.0, 0.0, 0.0), 0.01)[0].shape == (1, 1)


def test_covered_and_free_area_and_occupancy():
    r = region()
    inside = box_fp("a", 0.05, 0.05, 0.025, 0.025)  # 0.0025 m^2, aligned with the area raster
    half_out = box_fp("b", 0.2, 0.05, 0.02, 0.02)  # half of it outside the region
    assert g.covered_area(r, [inside]) == pytest.approx(0.0025, rel=0.05)
    assert g.covered_area(r, [inside, inside]) == pytest.approx(0.0025, rel=0.05)  # a union, not a sum
    assert g.covered_area(r, [half_out]) == pytest.approx(0.0008, rel=0.1)
    assert g.free_area(r, [inside]) == pytest.approx(0.02 - 0.0025, rel=0.01)
    assert g.free_area(r, iter([inside, half_out])) == pytest.approx(0.02 - 0.0033, rel=0.02)
    assert g.free_area(region(0, 0, 0.05, 0.05), [box_fp("c", 0.025, 0.025, 0.1, 0.1)]) == 0.0
    assert g.occupancy_ratio([inside, half_out], 0.01) == pytest.approx((0.0025 + 0.0016) / 0.01)
    assert g.occupancy_ratio([inside], 0.0) == math.inf


# ----------------------------------------------------------------------------------------------------------------
# Fitting


def assert_fits(fp: g.Footprint, spot, r: g.Region, occupants, margin: float) -> None:
    placed = fp.moved_to(*spot)
    pts = outline(placed)
    assert r.contains_points(pts[:, 0], pts[:, 1], margin - 1e-9).all(), "leaves the region or its margin"
    for o in occupants:
        assert clearance(placed, o) >= margin - 1e-6, f"closer than the margin to {o.name}"


def test_find_spot_pushes_along_the_preference_and_keeps_the_margin():
    r, fp = region(), box_fp("f", 0.0, 0.0, 0.02, 0.02)
    margin = 0.003
    right = g.find_spot(fp, r, [], prefer=(1.0, 0.0), margin=margin)
    left = g.find_spot(fp, r, [], prefer=(-1.0, 0.0), margin=margin)
    up = g.find_spot(fp, r, [], prefer=(0.0, 1.0), margin=margin)
    for spot in (right, left, up):
        assert_fits(fp, spot, r, [], margin)
    assert right[0] > 0.2 - 0.02 - margin - 2 * CELL and left[0] < 0.02 + margin + 2 * CELL
    assert up[1] > 0.1 - 0.02 - margin - 2 * CELL
    assert right[1] > 0.1 - 0.02 - margin - 2 * CELL  # then slid along the wall, towards +y
    down_right = g.find_spot(fp, r, [], prefer=(1.0, -0.01), margin=margin)
    assert down_right[1] < 0.02 + margin + 2 * CELL


def test_find_spot_uses_a_slot_just_big_enough_and_no_smaller():
    fp = disk_fp("f", 0.0, 0.0, 0.02)
    margin = 0.003
    blocker = box_fp("o", 0.05, 0.05, 0.05, 0.05)  # fills x 0..0.1 of the region
    need = 2 * 0.02 + 2 * margin
    for slack, found in ((3 * CELL, True), (-0.001, False)):
        r = region(0.0, 0.0, 0.1 + need + slack, 0.1)
        spot = g.find_spot(fp, r, [blocker], margin=margin)
        assert (spot is not None) == found
        assert g.fits(fp, r, [blocker], margin=margin) == found
        if spot is not None:
            assert_fits(fp, spot, r, [blocker], margin)


def test_a_footprint_bigger_than_the_region_fits_nowhere():
    assert g.find_spot(box_fp("f", 0, 0, 0.2, 0.2), region(), []) is None
    assert len(g.spots(box_fp("f", 0, 0, 0.2, 0.2), region(), [])) == 0


def test_spots_are_all_the_places_that_fit():
    r, fp = region(), box_fp("f", 0.0, 0.0, 0.02, 0.01)
    blocker = disk_fp("o", 0.1, 0.05, 0.03)
    found = g.spots(fp, r, [blocker], margin=0.003)
    assert found.shape[1] == 2 and len(found) > 100
    for spot in found[:: max(len(found) // 40, 1)]:
        assert_fits(fp, spot, r, [blocker], 0.003)
    # every grid cell centre not returned is a place where the footprint would not fit (with a cell's slack)
    x, y = g._centres(r.box, CELL)
    returned = {(round(a, 9), round(b, 9)) for a, b in found}
    missing = [(a, b) for a, b in zip(x.ravel(), y.ravel()) if (round(a, 9), round(b, 9)) not in returned]
    rng = np.random.default_rng(1)
    for k in rng.choice(len(missing), 60, replace=False):
        spot = missing[k]
        placed = fp.moved_to(*spot)
        pts = outline(placed)
        too_close = clearance(placed, blocker) < 0.003 + 2 * CELL
        leaves = not r.contains_points(pts[:, 0], pts[:, 1], 0.003 + 2 * CELL).all()
        assert too_close or leaves, spot


def test_grid_blocks_the_outside_and_occupants_with_the_margin():
    r = region()
    grid = g._grid(r, [box_fp("o", 0.1, 0.05, 0.02, 0.02)], 0.003, CELL)
    half_diag = CELL * math.sqrt(0.5)
    inner = r.contains_points(grid.x, grid.y, half_diag + 0.003)
    near = box_fp("o", 0.1, 0.05, 0.02, 0.02).covers(grid.x, grid.y, half_diag + 0.003)
    assert (grid.blocked == (~inner | near)).all()
    assert grid.blocked.any() and not grid.blocked.all()
    kernel, rx, ry = g._kernel(box_fp("f", 0.5, 0.5, 0.01, 0.006), CELL)
    assert (rx, ry) == (math.ceil((0.01 + half_diag) / CELL), math.ceil((0.006 + half_diag) / CELL))
    assert kernel.shape == (2 * rx + 1, 2 * ry + 1) and kernel[rx, ry]
    assert kernel.sum() == pytest.approx((2 * 0.01 + 2 * half_diag) * (2 * 0.006 + 2 * half_diag) / CELL**2, rel=0.5)
    assert not kernel[0, 0]


def test_conflicts_match_a_direct_check():
    r = region(0.0, 0.0, 0.06, 0.05)
    fp = box_fp("f", 0.0, 0.0, 0.008, 0.004)
    grid = g._grid(r, [disk_fp("o", 0.03, 0.025, 0.01)], 0.0, CELL)
    conflicts = g._conflicts(grid, fp)
    kernel, rx, ry = g._kernel(fp, CELL)
    nx, ny = grid.blocked.shape
    for i in range(nx):
        for j in range(ny):
            hit = False
            for di in range(-rx, rx + 1):
                for dj in range(-ry, ry + 1):
                    if kernel[di + rx, dj + ry]:
                        a, b = i + di, j + dj
                        hit |= not (0 <= a < nx and 0 <= b < ny) or bool(grid.blocked[a, b])
            assert conflicts[i, j] == hit, (i, j)


def test_mark_blocks_a_placed_footprint():
    r = region()
    grid = g._grid(r, [], 0.003, CELL)
    before = grid.blocked.copy()
    fp = disk_fp("f", 0.1, 0.05, 0.02)
    g._mark(grid, fp, 0.003)
    half_diag = CELL * math.sqrt(0.5)
    assert (grid.blocked == (before | fp.covers(grid.x, grid.y, half_diag + 0.003))).all()


def test_best_is_none_without_a_free_cell():
    grid = g._grid(region(), [], 0.0, CELL)
    assert g._best(grid, np.zeros_like(grid.blocked), (1.0, 0.0)) is None
    free = np.zeros_like(grid.blocked)
    free[3, 4] = True
    assert g._best(grid, free, (1.0, 0.0)) == (pytest.approx(grid.x[3, 4]), pytest.approx(grid.y[3, 4]))


def test_packings_fit_everything_at_once_without_overlap():
    r = region(0.0, 0.0, 0.3, 0.2)
    fps = [disk_fp("a", 0, 0, 0.045), disk_fp("b", 0, 0, 0.04), box_fp("c", 0, 0, 0.05, 0.03),
           disk_fp("d", 0, 0, 0.03)]
    obstacle = box_fp("o", 0.15, 0.1, 0.03, 0.03)
    arrangements = list(g.packings(fps, r, [obstacle], margin=0.003))
    assert 1 < len(arrangements) <= len(g.PREFERENCES)
    assert len({tuple(sorted(a.items())) for a in arrangements}) == len(arrangements)  # no repeats
    for spots in arrangements:
        assert set(spots) == {"a", "b", "c", "d"}
        placed = [fp.moved_to(*spots[fp.name]) for fp in fps]
        for k, fp in enumerate(placed):
            assert_fits(fps[k], spots[fp.name], r, [obstacle], 0.003)
            for other in placed[k + 1:]:
                assert clearance(fp, other) >= 0.003 - 1e-6
    assert g.pack(fps, r, [obstacle]) == arrangements[0]


def test_packing_places_the_largest_first_so_everything_fits():
    """Two big disks and a small one that fit only if the big ones go first (and each is pushed aside)."""
    r = region(0.0, 0.0, 0.25, 0.11)
    fps = [disk_fp("small", 0, 0, 0.02), disk_fp("big1", 0, 0, 0.046), disk_fp("big2", 0, 0, 0.046)]
    spots = g.pack(fps, r, [], margin=0.002)
    assert spots is not None
    assert abs(spots["big1"][0] - spots["big2"][0]) > 0.09


def test_pack_says_none_when_they_cannot_all_fit():
    r = region(0.0, 0.0, 0.1, 0.1)
    assert g.pack([disk_fp("a", 0, 0, 0.04), disk_fp("b", 0, 0, 0.04)], r, []) is None
    assert list(g.packings([disk_fp("a", 0, 0, 0.04), disk_fp("b", 0, 0, 0.04)], r, [])) == []
    assert g.pack([disk_fp("a", 0, 0, 0.04)], r, []) is not None


# ----------------------------------------------------------------------------------------------------------------
# Round interiors


def test_fit_in_disk_moves_a_footprint_just_inside():
    fp = g.Footprint("t", g.Box2D(-0.1, -0.02, 0.1, 0.02), (g.Stadium(-0.08, 0.0, 0.08, 0.0, 0.02),))
    assert g.fit_in_disk(fp, 0.0, 0.0, 0.2, (0.05, 0.0)) == (0.05, 0.0)  # already inside: unchanged
    x, y = g.fit_in_disk(fp, 0.0, 0.0, 0.2, (0.3, 0.0))
    assert fp.moved_to(x, y).farthest_from(0.0, 0.0) == pytest.approx(0.2, abs=1e-6)
    assert y == pytest.approx(0.0) and x == pytest.approx(0.1, abs=1e-6)
    assert g.fit_in_disk(fp, 0.0, 0.0, 0.09, (0.3, 0.0)) is None  # longer than the disk is wide


# ----------------------------------------------------------------------------------------------------------------
# Support regions


def test_convex_hull():
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5], [0.5, 0.0], [1, 1]])
    hull = g.convex_hull(square)
    assert hull.tolist() == [[0, 0], [1, 0], [1, 1], [0, 1]]
    assert g.convex_hull(np.array([[0, 0], [1, 1], [2, 2]])).tolist() == [[0, 0], [2, 2]]
    assert g.convex_hull(np.array([[3, 4]])).tolist() == [[3, 4]]
    assert g.convex_hull(np.array([[1, 0], [0, 0]])).tolist() == [[0, 0], [1, 0]]
    # repeated points count once, and points sharing an x are ordered by y
    assert g.convex_hull(np.array([[1, 1], [1, 1]])).tolist() == [[1, 1]]
    assert g.convex_hull(np.array([[0, 1], [0, 0], [0, 1]])).tolist() == [[0, 0], [0, 1]]
    assert g.convex_hull(np.array([[0, 2], [1, 0], [0, 0], [0, 1], [1, 0]])).tolist() == [[0, 0], [1, 0], [0, 2]]
    assert g.convex_hull(np.zeros((0, 2))).shape == (0, 2)


def test_support_margin_inside_outside_and_degenerate():
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    assert g.support_margin(square, (0.5, 0.5), 0.0) == pytest.approx(0.5)
    assert g.support_margin(square, (0.9, 0.5), 0.01) == pytest.approx(0.11)
    assert g.support_margin(square, (1.2, 0.5), 0.01) == pytest.approx(-0.19)
    assert g.support_margin(square, (1.3, 1.4), 0.0) == pytest.approx(-0.5)
    assert g.support_margin(np.array([[0.0, 0.0]]), (0.0, 0.003), 0.002) == pytest.approx(-0.001)
    assert g.support_margin(np.array([[0.0, 0.0], [1.0, 0.0]]), (0.5, 0.001), 0.002) == pytest.approx(0.001)
    assert g.support_margin(np.array([[0.0, 0.0], [1.0, 0.0]]), (1.5, 0.0), 0.002) == pytest.approx(-0.498)
    assert g.support_depth(square, 0.0) == pytest.approx(0.5)
    assert g.support_depth(np.array([[0.0, 0.0]]), 0.002) == pytest.approx(0.002)
    assert g.support_margin(np.array([[0.0, 0.0], [1.0, 0.0]]), (2.0, 1.0), 0.0) == pytest.approx(-math.sqrt(2))
    assert g.support_margin(np.array([[0.0, 0.0], [1.0, 0.0]]), (-1.0, 1.0), 0.0) == pytest.approx(-math.sqrt(2))
    assert g.support_margin(np.array([[0.0, 0.0], [0.0, 0.0]]), (0.3, 0.4), 0.0) == pytest.approx(-0.5)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-1, 1), st.floats(-1, 1)), min_size=3, max_size=12),
       st.tuples(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5)))
def test_support_margin_is_the_signed_distance_to_the_hull(points, query):
    pts = np.asarray(points)
    hull = g.convex_hull(pts)
    if len(hull) < 3:
        return
    # sample the hull's boundary finely; the margin's size is the distance to it, its sign inside/outside
    boundary = np.vstack([a + np.linspace(0, 1, 200)[:, None] * (b - a)
                          for a, b in zip(hull, np.roll(hull, -1, axis=0))])
    distance = np.min(np.linalg.norm(boundary - np.asarray(query), axis=1))
    margin = g.support_margin(pts, query, 0.0)
    assert abs(abs(margin) - distance) <= 0.02
    # the hull contains every input point (within rounding)
    assert all(g.support_margin(pts, tuple(q), 0.0) >= -1e-9 for q in pts)
    # the env's one-hull call gives both figures exactly as the two calls do
    assert g.support_margin_and_depth(pts, query, 0.01) == (g.support_margin(pts, query, 0.01),
                                                           g.support_depth(pts, 0.01))


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(["rect", "disk", "stadium"]), st.floats(-0.5, 0.5), st.floats(-0.5, 0.5),
       st.floats(0.01, 0.2), st.floats(0.01, 0.2), st.floats(0, math.pi), st.floats(-0.5, 0.5), st.floats(-0.5, 0.5))
def test_farthest_from_is_the_farthest_outline_point(kind, cx, cy, a, b, yaw, px, py):
    if kind == "rect":
        shape = g.Rect(cx, cy, a, b, yaw)
    elif kind == "disk":
        shape = g.Disk(cx, cy, a)
    else:
        shape = g.Stadium(cx, cy, cx + b * math.cos(yaw), cy + b * math.sin(yaw), a)
    fp = g.Footprint("f", g.Box2D(-1, -1, 1, 1), (shape,))
    pts = outline(fp, 800)
    brute = float(np.max(np.hypot(pts[:, 0] - px, pts[:, 1] - py)))
    assert fp.farthest_from(px, py) == pytest.approx(brute, abs=2e-3)


def test_keep_out_boxes_grow_by_the_erosion_on_every_side():
    keep = g.Box2D(0.08, 0.03, 0.12, 0.07)
    r = region(keep_out=[keep])
    x = np.array([0.075, 0.125, 0.1, 0.1, 0.1])
    y = np.array([0.05, 0.05, 0.025, 0.075, 0.05])
    assert r.contains_points(x, y, 0.004).tolist() == [True, True, True, True, False]
    assert r.contains_points(x, y, 0.006).tolist() == [False, False, False, False, False]


def test_the_grid_blocks_every_occupant_even_where_they_overlap():
    r = region()
    a, b = disk_fp("a", 0.08, 0.05, 0.02), disk_fp("b", 0.1, 0.05, 0.02)
    grid = g._grid(r, [a, b], 0.0, CELL)
    half_diag = CELL * math.sqrt(0.5)
    for fp in (a, b):
        assert grid.blocked[fp.covers(grid.x, grid.y, half_diag)].all()


def test_centres_of_a_box_away_from_the_origin():
    x, y = g._centres(g.Box2D(1.0, 2.0, 1.012, 2.028), 0.005)
    assert x.shape == (3, 6) and x[0, 0] == pytest.approx(1.0025) and y[0, -1] == pytest.approx(2.0275)


def test_fit_in_disk_off_axis():
    fp = disk_fp("t", 0.0, 0.0, 0.03)
    x, y = g.fit_in_disk(fp, 0.5, 0.2, 0.1, (0.5 + 0.3, 0.2 + 0.4))  # aimed 0.5 from the centre, up and right
    assert math.hypot(x - 0.5, y - 0.2) == pytest.approx(0.07, abs=1e-6)
    assert (x - 0.5) / (y - 0.2) == pytest.approx(0.75)  # moved straight towards the centre
    assert g.fit_in_disk(fp, 0.5, 0.2, 0.1, (0.5 + 0.3, 0.2)) == (pytest.approx(0.57, abs=1e-6), pytest.approx(0.2))
