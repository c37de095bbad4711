"""Settling: the scene simulated under gravity, so that a success is one that physics holds.

The environment itself is kinematic (skills teleport bodies, checks are geometric). Whether a state is physical is
asked here: a fresh pybullet world is built from the state (fixed counter, fridge with its door welded at its
angle, and the backsplash; every other body dynamic, with the masses of ``scene.mass_properties`` and the friction
below), simulated for ``SETTLE_SECONDS``, and the bodies' final poses returned. A fresh world per call makes the
result a function of the state alone (no contact caches or solver warm starts carried over), so it is
deterministic, and the kinematic state is never touched.
"""

from __future__ import annotations

import math
import os
import tempfile
from typing import Iterable, Mapping

import numpy as np
import pybullet as p

from .assets import object_urdf, scenery_urdf
from .scene import SceneSpec, mass_properties

SETTLE_SECONDS = 1.0
TIME_STEP = 1.0 / 240.0
GRAVITY = 9.81
# Every body gets these coefficients; Bullet combines a contact pair's as their product, so a contact has
# friction 0.8 x 0.8 = 0.64 (food on ceramic or wood), rolling and spinning friction 1e-6 (next to nothing).
LATERAL_FRICTION = 0.8
ROLLING_FRICTION = 0.001
SPINNING_FRICTION = 0.001
RESTITUTION = 0.0

Pose = tuple[float, float, float, float]
Settled = tuple[tuple[float, float, float], tuple[float, float, float, float]]  # link-frame position, quaternion


def _quat(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


def settle(
    scene: SceneSpec,
    poses: Mapping[str, Pose],
    doors: Mapping[str, float],
    exclude: Iterable[str] = (),
    seconds: float = SETTLE_SECONDS,
) -> dict[str, Settled]:
    """The pose (body-frame origin, orientation) of every movable body not in ``exclude`` after ``seconds`` of
    simulation from ``poses`` at rest."""
    skip = set(exclude)
    client = p.connect(p.DIRECT)
    try:
        p.setGravity(0.0, 0.0, -GRAVITY, physicsClientId=client)
        p.setPhysicsEngineParameter(fixedTimeStep=TIME_STEP, deterministicOverlappingPairs=1,
                                    physicsClientId=client)
        dynamic: dict[str, tuple[int, np.ndarray]] = {}
        with tempfile.TemporaryDirectory(prefix="settle_") as tmp:
            def load(name: str, text: str, pose: Pose, fixed: bool) -> int:
                path = os.path.join(tmp, f"{name}.urdf")
                with open(path, "w") as fh:
                    fh.write(text)
                return p.loadURDF(path, pose[:3], _quat(pose[3]), useFixedBase=fixed,
                                  flags=p.URDF_USE_IMPLICIT_CYLINDER, physicsClientId=client)

            if scene.scenery:
                _surface(load("scenery", scenery_urdf(scene.scenery), (0.0, 0.0, 0.0, 0.0), True), client)
            for spec in scene.objects:
                if spec.name in skip:
                    continue
                if not spec.movable:  # the counter, the fridge: fixed, a door welded where it stands
                    urdf = object_urdf(spec, door_fixed_at=doors.get(spec.name, 0.0))
                    _surface(load(spec.name, urdf, poses[spec.name], True), client)
                    continue
                mass, com = mass_properties(spec)
                uid = load(spec.name, object_urdf(spec, inertial=(mass, com)), poses[spec.name], False)
                _surface(uid, client)
                dynamic[spec.name] = (uid, np.asarray(com))
        for _ in range(int(round(seconds / TIME_STEP))):
            p.stepSimulation(physicsClientId=client)
        out: dict[str, Settled] = {}
        for name, (uid, com) in dynamic.items():
            # pybullet reports the base's centre-of-mass frame; the scene's poses are of the body frame.
            position, quaternion = p.getBasePositionAndOrientation(uid, physicsClientId=client)
            rot = np.asarray(p.getMatrixFromQuaternion(quaternion)).reshape(3, 3)
            origin = np.asarray(position) - rot @ com
            out[name] = (tuple(float(c) for c in origin), tuple(float(c) for c in quaternion))
        return out
    finally:
        p.disconnect(physicsClientId=client)


def _surface(uid: int, client: int) -> None:
    for link in range(-1, p.getNumJoints(uid, physicsClientId=client)):
        p.changeDynamics(uid, link, lateralFriction=LATERAL_FRICTION, rollingFriction=ROLLING_FRICTION,
                         spinningFriction=SPINNING_FRICTION, restitution=RESTITUTION, physicsClientId=client)
