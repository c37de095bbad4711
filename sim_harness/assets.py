"""Generated URDF text for the scene's bodies: every shape a primitive, nothing read from disk or downloaded."""

from __future__ import annotations

import math
from typing import Iterable, Optional

from .scene import RGBA, ObjectSpec, Primitive


def _geometry(s: Primitive) -> str:
    if s.kind == "box":
        hx, hy, hz = s.size
        return f'<box size="{2 * hx:.6f} {2 * hy:.6f} {2 * hz:.6f}"/>'
    if s.kind == "cylinder":
        return f'<cylinder radius="{s.size[0]:.6f}" length="{s.size[1]:.6f}"/>'
    if s.kind == "sphere":
        return f'<sphere radius="{s.size[0]:.6f}"/>'
    return f'<capsule radius="{s.size[0]:.6f}" length="{s.size[1]:.6f}"/>'


def _origin(s: Primitive) -> str:
    x, y, z = s.xyz
    pitch = math.pi / 2 if s.lying else 0.0
    return f'<origin xyz="{x:.6f} {y:.6f} {z:.6f}" rpy="0 {pitch:.6f} {s.yaw:.6f}"/>'


Inertial = tuple[float, tuple[float, float, float]]  # mass (kg), centre of mass in the link frame

_KINEMATIC: Inertial = (0.1, (0.0, 0.0, 0.0))  # the kinematic world never steps, so any mass does


def _link(name: str, shapes: Iterable[Primitive], rgba: RGBA, inertial: Inertial = _KINEMATIC) -> str:
    # The inertia tensor is left to pybullet, which computes it from the collision shapes and the mass.
    mass, (cx, cy, cz) = inertial
    parts = [f'<link name="{name}">',
             f'<inertial><origin xyz="{cx:.6f} {cy:.6f} {cz:.6f}"/><mass value="{mass:.6f}"/>'
             '<inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial>']
    for i, s in enumerate(shapes):
        r, g, b, a = s.rgba or rgba
        parts.append(
            f'<visual>{_origin(s)}<geometry>{_geometry(s)}</geometry>'
            f'<material name="{name}_m{i}"><color rgba="{r:.4f} {g:.4f} {b:.4f} {a:.4f}"/></material></visual>'
        )
        if s.collide:
            parts.append(f"<collision>{_origin(s)}<geometry>{_geometry(s)}</geometry></collision>")
    parts.append("</link>")
    return "\n".join(parts)  # one element a line: pybullet's URDF reader fails on lines near 9 kB


def object_urdf(spec: ObjectSpec, inertial: Inertial = _KINEMATIC, door_fixed_at: Optional[float] = None) -> str:
    """One body; the minifridge gets a second link, its door, on a revolute joint (or, with ``door_fixed_at``,
    welded at that angle, as the settling simulation wants it)."""
    links = [_link("base", spec.shapes, spec.rgba, inertial)]
    joints = []
    if spec.door is not None:
        d = spec.door
        links.append(_link("door", d.shapes, d.rgba))
        hx, hy, hz = d.hinge
        joint = '<joint name="door_hinge" type="{}"><parent link="base"/><child link="door"/>'
        if door_fixed_at is not None:
            joints.append(joint.format("fixed") + f'<origin xyz="{hx:.6f} {hy:.6f} {hz:.6f}" '
                          f'rpy="0 0 {d.axis_sign * door_fixed_at:.6f}"/></joint>')
        else:
            joints.append(
                joint.format("revolute") + f'<origin xyz="{hx:.6f} {hy:.6f} {hz:.6f}" rpy="0 0 0"/>'
                f'<axis xyz="0 0 {d.axis_sign:.1f}"/>'
                f'<limit lower="0" upper="{max(d.open_angle, 0.01) + 0.2:.6f}" effort="10" velocity="1"/></joint>'
            )
    body = "\n".join(links + joints)
    return f'<?xml version="1.0"?>\n<robot name="{spec.name}">\n{body}\n</robot>'


def scenery_urdf(shapes: Iterable[Primitive], rgba: Optional[RGBA] = None) -> str:
    return f'<?xml version="1.0"?><robot name="scenery">{_link("base", shapes, rgba or (0.7, 0.7, 0.7, 1))}</robot>'
