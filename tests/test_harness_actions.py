"""Skills, predicates and failures of the kitchen harness on hand-built scenes (real pybullet, no mocks)."""

from __future__ import annotations


import numpy as np
import pytest
from apivot_client.models import Action

from apivot_client.task_language import Goal, parse_fact
from sim_harness import geometry
from sim_harness.env import KitchenEnv
from sim_harness.scene import CameraSpec, ObjectSpec, Primitive, SceneSpec, counter, distractor, food, minifridge
from sim_harness.scene import open_container
from sim_harness.suites import hand_built

TOP = 0.9


def kitchen(*objects: ObjectSpec, door_open: bool = True, fridge: tuple[float, float, float] = (0.5, 0.42, 0.4)
            ) -> SceneSpec:
    """A 1.3 m counter with a minifridge at its +y end, a fixed camera, and the given objects."""
    bench = counter("counter_1", 1.3, 0.65, TOP, (0.6, 0.5, 0.4, 1.0))
    w, d, h = fridge
    box = minifridge("minifridge_1", w, d, h, (0.65 - d / 2 - 0.02, 0.65 - w / 2 - 0.05, TOP, 0.0), hinge_side=1,
                     door_open=door_open, rgba=(0.9, 0.9, 0.92, 1.0))
    camera = CameraSpec(eye=(-0.75, -0.1, TOP + 0.95), target=(0.33, 0.0, TOP + 0.05), fov_deg=58.0)
    anchors = ((0.5, -0.45, TOP + 0.34), (0.5, -0.15, TOP + 0.34))
    floor = (Primitive("box", (3.0, 3.0, 0.01), (0.3, 0.0, -0.01), rgba=(0.4, 0.4, 0.4, 1.0)),)
    parented = [o if o.parent else _on(o, "counter_1") for o in objects]
    return SceneSpec((bench, _on(box, "counter_1")) + tuple(parented), camera, anchors, floor)


def _on(spec: ObjectSpec, parent: str) -> ObjectSpec:
    from dataclasses import replace

    return replace(spec, parent=parent)


def bowl(name: str, x: float, y: float, radius: float = 0.06, z: float = TOP, parent: str | None = None) -> ObjectSpec:
    return open_container(name, "bowl", radius, 0.06, (x, y, z + 0.0005, 0.0), (0.3, 0.4, 0.8, 1.0), parent=parent)


def fridge_floor(env: KitchenEnv) -> tuple[np.ndarray, np.ndarray]:
    return env.interior_bounds("minifridge_1")


def aim(env: KitchenEnv, x: float, y: float, z: float) -> tuple[float, float]:
    u, v = env.project((x, y, z))
    return float(round(u)), float(round(v))


def place(obj: str, target: str, uv: tuple[float, float]) -> Action:
    return Action(op="place", object=obj, target=target, point=uv)


def containment(*bowls: str) -> Goal:
    return Goal("containment", tuple(bowls), region="minifridge_1")


@pytest.fixture
def closed_fridge_env():
    scene = kitchen(bowl("bowl_1", 0.3, -0.3), door_open=False)
    with KitchenEnv(hand_built(scene, containment("bowl_1"))) as env:
        yield env


def test_placing_into_a_closed_fridge_fails_and_changes_nothing(closed_fridge_env):
    env = closed_fridge_env
    assert env.step(Action(op="pick", object="bowl_1")).ok
    lo, hi = fridge_floor(env)
    uv = aim(env, (lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2])
    before = env.save_state()
    result = env.step(place("bowl_1", "minifridge_1", uv))
    assert not result.ok and result.reason == "minifridge_1 door is closed"
    assert env.save_state() == before
    # open needs a free hand
    result = env.step(Action(op="open", object="minifridge_1"))
    assert not result.ok and result.reason.startswith("hand full")
    assert env.step(place("bowl_1", "counter_1", aim(env, 0.3, -0.3, TOP))).ok
    assert env.step(Action(op="open", object="minifridge_1")).ok
    assert "minifridge_1 door is open" in env.observe().constraints
    assert env.step(Action(op="pick", object="bowl_1")).ok
    assert env.step(place("bowl_1", "minifridge_1", uv)).ok
    assert env.inside("bowl_1", "minifridge_1") and env.success()


def test_objects_shut_in_a_closed_fridge_cannot_be_picked_nor_seen():
    lo_x, hi_y = 0.65 - 0.42 / 2 - 0.02, 0.65 - 0.5 / 2 - 0.05
    inside = bowl("bowl_2", lo_x, hi_y, radius=0.05, z=TOP + 0.015, parent="minifridge_1")
    scene = kitchen(bowl("bowl_1", 0.3, -0.3), inside, door_open=False)
    with KitchenEnv(hand_built(scene, containment("bowl_1"))) as env:
        assert env.inside("bowl_2", "minifridge_1")
        result = env.step(Action(op="pick", object="bowl_2"))
        assert not result.ok and result.reason == "minifridge_1 door is closed"
        obs = env.observe()
        assert "bowl_2" not in [o.name for o in obs.objects]
        assert env.step(Action(op="open", object="minifridge_1")).ok
        obs = env.observe()
        assert "bowl_2" in [o.name for o in obs.objects]
        assert "bowl_2 is inside minifridge_1" in obs.constraints
        assert env.step(Action(op="pick", object="bowl_2")).ok


def _nearly_full_fridge() -> SceneSpec:
    fx, fy = 0.65 - 0.42 / 2 - 0.02, 0.65 - 0.5 / 2 - 0.05
    # two tall cartons (nothing fits on top) leave a strip about 0.13 m deep at the front of the fridge
    cartons = [
        distractor(f"carton_{k}", "carton", (0.26, 0.2, 0.34), (fx + 0.06, fy + s * 0.11, TOP + 0.0155, 0.0),
                   (0.9, 0.9, 0.9, 1.0), parent="minifridge_1")
        for k, s in ((1, -1), (2, 1))
    ]
    return kitchen(bowl("bowl_1", 0.25, -0.35, radius=0.1), bowl("bowl_2", 0.3, 0.0, radius=0.055), *cartons)


def test_a_large_bowl_does_not_fit_a_nearly_full_fridge():
    with KitchenEnv(hand_built(_nearly_full_fridge(), containment("bowl_1", "bowl_2"))) as env:
        region = env.region("minifridge_1")
        occupants = [env.footprint(o) for o in env.occupants("minifridge_1")]
        assert sorted(env.occupants("minifridge_1")) == ["carton_1", "carton_2"]
        assert not geometry.fits(env.footprint("bowl_1"), region, occupants)
        assert geometry.fits(env.footprint("bowl_2"), region, occupants)
        assert geometry.free_area(region, occupants) < 0.5 * region.area
        lo, hi = fridge_floor(env)
        assert env.step(Action(op="pick", object="bowl_1")).ok
        tried = 0
        for x in np.linspace(lo[0], hi[0], 9):
            for y in np.linspace(lo[1], hi[1], 9):
                result = env.step(place("bowl_1", "minifridge_1", aim(env, x, y, lo[2])))
                assert not result.ok, f"the large bowl went in at ({x:.3f}, {y:.3f})"
                tried += 1
        assert tried == 81 and env.hands == ("bowl_1",)
        # ...while the small one does, where the free strip is
        assert env.step(place("bowl_1", "counter_1", aim(env, 0.25, -0.35, TOP))).ok
        spot = geometry.find_spot(env.footprint("bowl_2"), region, occupants)
        assert env.step(Action(op="pick", object="bowl_2")).ok
        assert env.step(place("bowl_2", "minifridge_1", aim(env, spot[0], spot[1], lo[2]))).ok
        assert env.inside("bowl_2", "minifridge_1")


def test_a_pixel_on_a_target_lands_inside_it():
    tomato = food("tomato_1", "tomato", (0.03, 0.06), (0.1, -0.45, TOP + 0.0005, 0.0), (0.9, 0.1, 0.1, 1.0))
    scene = kitchen(bowl("bowl_1", 0.3, -0.2, radius=0.08), tomato)
    goal = Goal("sorting", ("tomato_1",), ("bowl_1", "minifridge_1"))
    with KitchenEnv(hand_built(scene, goal)) as env:
        obs = env.observe()
        points = {o.name: o.point for o in obs.objects}
        assert env.step(Action(op="pick", object="tomato_1")).ok
        assert "tomato_1 is held" in env.observe().constraints
        # the bowl's listed point is its projected centre, which an oblique camera sees on the far inner wall
        assert env.step(place("tomato_1", "bowl_1", points["bowl_1"])).ok
        assert env.inside("tomato_1", "bowl_1")
        assert env.parent("tomato_1") == "bowl_1"
        assert "tomato_1 is inside bowl_1" in env.observe().constraints
        # and the fridge's own centre point puts things inside it
        assert env.step(Action(op="pick", object="bowl_1")).ok
        assert env.carried_by("bowl_1") == ["tomato_1"]
        assert env.step(place("bowl_1", "minifridge_1", points["minifridge_1"])).ok
        assert env.inside("bowl_1", "minifridge_1") and env.inside("tomato_1", "bowl_1")
        facts = env.observe().constraints
        assert "bowl_1 is inside minifridge_1" in facts and "tomato_1 is inside bowl_1" in facts
        assert all(parse_fact(line) is not None for line in facts)


def test_a_place_that_would_interpenetrate_fails():
    bottle = distractor("bottle_1", "bottle", (0.07, 0.07, 0.25), (0.3, -0.1, TOP + 0.0005, 0.0), (0.2, 0.5, 0.3, 1))
    scene = kitchen(bowl("bowl_1", 0.3, -0.45), bottle)
    with KitchenEnv(hand_built(scene, containment("bowl_1"))) as env:
        assert env.step(Action(op="pick", object="bowl_1")).ok
        before = env.save_state()
        # bowl radius 0.06 + bottle radius 0.035 > 0.08: the footprints overlap by 1.5 cm
        result = env.step(place("bowl_1", "counter_1", aim(env, 0.3, -0.1 - 0.08, TOP)))
        assert not result.ok and result.reason == "collision with bottle_1"
        assert env.save_state() == before
        result = env.step(place("bowl_1", "counter_1", aim(env, 0.3, -0.1 - 0.1, TOP)))
        assert result.ok, result.reason
        lo, _ = env.aabb("bowl_1")
        assert 0 < lo[2] - TOP <= 0.001  # resting on the counter, not floating


def test_points_on_the_wrong_target_are_refused():
    scene = kitchen(bowl("bowl_1", 0.3, -0.3), bowl("bowl_2", 0.3, 0.0, radius=0.08))
    with KitchenEnv(hand_built(scene, containment("bowl_1"))) as env:
        assert env.step(Action(op="pick", object="bowl_1")).ok
        result = env.step(place("bowl_1", "minifridge_1", aim(env, 0.2, -0.4, TOP)))
        assert not result.ok and result.reason == "bowl_1 would land on counter_1, not on or inside minifridge_1"
        assert not env.step(Action(op="pick", object="bowl_2")).ok  # one arm
        assert not env.step(Action(op="pick", object="counter_1")).ok
        assert env.step(Action(op="open", object="minifridge_1")).reason == "minifridge_1 door is already open"


def test_lifting_a_pixel_matches_the_depth_image_and_projection_matches_the_mask():
    scene = kitchen(bowl("bowl_1", 0.3, -0.3))
    with KitchenEnv(hand_built(scene, containment("bowl_1"))) as env:
        obs = env.observe()
        cam = obs.camera
        for u, v in [(500, 700), (300, 600), (700, 450), (820, 640)]:
            col, row = cam.pixel_from_uv(u, v)
            # sample the depth image at the nearest pixel and compare with the exact ray hit at that pixel centre
            c, r = int(round(col)), int(round(row))
            uc, vc = (c + 0.5) / cam.width * 1000, (r + 0.5) / cam.height * 1000
            from_depth = cam.unproject(uc, vc, float(obs.depth[r, c]))
            hit = env.lift(uc, vc)
            assert np.linalg.norm(from_depth - hit.point) < 0.006
        for o in obs.objects:
            if o.name in ("bowl_1", "minifridge_1"):
                c, r = (int(round(x)) for x in cam.pixel_from_uv(*o.point))
                window = obs.segmentation[r - 2 : r + 3, c - 2 : c + 3]
                assert (np.vectorize(obs.body_names.get)(window) == o.name).any()


def test_snapshots_restore_the_exact_image():
    scene = kitchen(bowl("bowl_1", 0.3, -0.3))
    with KitchenEnv(hand_built(scene, containment("bowl_1"))) as env:
        first = env.observe().rgb.tobytes()
        with env.snapshot():
            assert env.step(Action(op="pick", object="bowl_1")).ok
            lo, hi = fridge_floor(env)
            assert env.step(place("bowl_1", "minifridge_1", aim(env, (lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2,
                                                               lo[2]))).ok
            assert env.success()
            assert env.observe().rgb.tobytes() != first
        assert not env.success()
        assert env.observe().rgb.tobytes() == first


def test_sorting_success_accepts_either_assignment():
    items = [food("tomato_1", "tomato", (0.03, 0.06), (0.05, -0.5, TOP + 0.0005, 0.0), (0.9, 0.1, 0.1, 1)),
             food("carrot_1", "carrot", (0.014, 0.12), (0.1, -0.2, TOP + 0.0005, 0.3), (0.9, 0.5, 0.1, 1))]
    scene = kitchen(bowl("bowl_1", 0.35, -0.35, radius=0.09), bowl("bowl_2", 0.35, -0.05, radius=0.09), *items)
    goal = Goal("sorting", ("tomato_1", "carrot_1"), ("bowl_1", "bowl_2"))
    for first, second in (("bowl_1", "bowl_2"), ("bowl_2", "bowl_1")):
        with KitchenEnv(hand_built(scene, goal)) as env:
            for item, target in (("tomato_1", first), ("carrot_1", second)):
                x, y, z, _ = env.pose(target)
                assert env.step(Action(op="pick", object=item)).ok
                assert env.step(place(item, target, aim(env, x, y, z + 0.008))).ok, item
            assert env.success()
    with KitchenEnv(hand_built(scene, goal)) as env:  # both in one bowl is not sorted
        for item in ("tomato_1", "carrot_1"):
            x, y, z, _ = env.pose("bowl_1")
            assert env.step(Action(op="pick", object=item)).ok
            offset = -0.04 if item == "tomato_1" else 0.04
            assert env.step(place(item, "bowl_1", aim(env, x, y + offset, z + 0.008))).ok
        assert env.inside("tomato_1", "bowl_1") and env.inside("carrot_1", "bowl_1")
        assert not env.success()


def test_unknown_objects_and_bad_places_are_reasons_not_crashes(closed_fridge_env):
    env = closed_fridge_env
    assert env.step(Action(op="pick", object="spoon_9")).reason == "unknown object 'spoon_9'"
    assert env.step(place("bowl_1", "counter_1", (500, 500))).reason == "bowl_1 is not held"
    assert env.step(Action(op="open", object="bowl_1")).reason == "bowl_1 has no door to open"
    assert env.step(Action(op="pick", object="bowl_1")).ok
    assert env.step(place("bowl_1", "bowl_1", (500, 500))).reason == "cannot place bowl_1 on or in bowl_1"
    assert not env.step(place("bowl_1", "counter_1", (0, 0))).ok  # the wall, not the counter


def test_a_door_whose_swing_is_blocked_does_not_open():
    scene = kitchen(bowl("bowl_1", 0.02, 0.42), door_open=False)
    with KitchenEnv(hand_built(scene, containment("bowl_1"))) as env:
        result = env.step(Action(op="open", object="minifridge_1"))
        assert not result.ok and result.reason == "minifridge_1 door is blocked by bowl_1"
        assert not env.door_open("minifridge_1")
        assert env.step(Action(op="pick", object="bowl_1")).ok
        assert env.step(place("bowl_1", "counter_1", aim(env, 0.3, -0.4, TOP))).ok
        assert env.step(Action(op="open", object="minifridge_1")).ok


def test_two_arms_hold_two_objects():
    scene = kitchen(bowl("bowl_1", 0.3, -0.3), bowl("bowl_2", 0.3, 0.0), door_open=False)
    with KitchenEnv(hand_built(scene, containment("bowl_1", "bowl_2"), n_arms=2)) as env:
        assert env.step(Action(op="pick", object="bowl_1")).ok
        assert env.step(Action(op="pick", object="bowl_2")).ok
        assert env.hands == ("bowl_1", "bowl_2")
        assert env.step(Action(op="open", object="minifridge_1")).reason == "hands full: open needs a free hand"
        obs = env.observe()
        assert {"bowl_1", "bowl_2"} <= {o.name for o in obs.objects}
        assert obs.n_arms == 2 and "bowl_2 is held" in obs.constraints
