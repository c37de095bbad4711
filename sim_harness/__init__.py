"""sim_harness: the PyBullet kitchen task suite, its expert planner, and the tools built on them.

The API others build on (evaluation, dataset generation) is small and kept stable::

    from sim_harness.suites import SUITES, make_instance, hand_built, TaskInstance
    instance = make_instance("containment/id", index=0, seed=0)   # deterministic; only solvable instances exist
    # SUITES: containment/{train,id,long_horizon,complex}, sorting/{train,id,long_horizon,complex},
    #         storing_leftovers/id
    # TaskInstance: suite, family, split, index, seed, goal (apivot_client.task_language.Goal), scene (SceneSpec:
    #   all that rebuilds the world), occupancy_ratio, n_prerequisites, sorting_regime ("both_valid" | "one_valid" | None),
    #   reference_plan (the expert's plan from the start), attempt, n_arms; to_dict() / from_dict() for JSON.

    from sim_harness.env import KitchenEnv
    env = KitchenEnv(instance, image_size=448)   # its own pybullet DIRECT client; env.close() or `with KitchenEnv(...)`
    obs = env.observe()       # Observation: rgb (H,W,3) uint8, depth (H,W) float32 metres along the optical axis,
                              # segmentation (H,W) int32, camera (sim_harness.camera.Camera: intrinsics K,
                              # world_from_camera, pybullet view/projection matrices), objects
                              # (list[apivot_client.models.SceneObject], visible + held, centre projected 0-1000),
                              # constraints (fact lines), goal (Goal.sentence()), n_arms; obs.png() -> PNG bytes
    res = env.step(action)    # apivot_client.models.Action -> StepResult(ok, reason); failure leaves state unchanged
    env.success()             # the goal predicate, read from simulator state
    env.settled_success()     # (ok, why not): the goal after 1 s of pybullet settling (sim_harness.physics) -- what
                              # an episode's success is; the kinematic state is left untouched
    with env.snapshot():      # undone at the end of the block (save_state()/restore_state() underneath)
        env.step(...); future = env.observe()

    from sim_harness.expert import ExpertPlanner
    plan = ExpertPlanner().plan(env)   # list[Action]; (u, v) are projections into the camera image, integers

    from sim_harness import geometry   # XY footprints and regions: free_area, footprint_area, fits, find_spot, pack
    env.footprint(name)                # geometry.Footprint at the current pose (projected box + exact shapes)
    env.region(name)                   # geometry.Region: a container's interior floor, or the counter top
    env.occupants(name)                # names of the objects in that region now
    env.inside(obj, container), env.container_of(obj), env.parent(obj), env.door_open(fridge), env.hands

Command line: ``python -m sim_harness render --suite S --index I [--seed 0] --out scene.png`` (``sim_harness.cli``;
other modules add their commands to ``sim_harness.cli.app``). See docs/harness.md for the world, the skills'
rules, the fact lines and the suites.
"""
