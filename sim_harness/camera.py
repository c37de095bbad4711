"""The pinhole camera: pybullet's view/projection matrices and the same camera as OpenCV intrinsics/extrinsics.

Conventions (shared by rendering, lifting and projection, so they cannot drift apart):
- pixel (col, row) has its centre at integer coordinates; ``cx = (W - 1) / 2``, ``cy = (H - 1) / 2``;
- normalised image coordinates run from the image's left/top edge (0) to its right/bottom edge (1000):
  ``u = 1000 * (col + 0.5) / W``, ``v = 1000 * (row + 0.5) / H`` -- the contract's object points and place
  coordinates. A given (u, v) is the same camera ray at every image size;
- camera frame (OpenCV): x right, y down, z forward; ``world_from_camera`` maps it to the world;
- depth images hold metres along the optical axis (z in the camera frame), converted from the z-buffer as
  ``far * near / (far - (far - near) * d)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as p

from .scene import CameraSpec

_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True)
class Camera:
    width: int
    height: int
    fov_deg: float
    near: float
    far: float
    eye: np.ndarray  # (3,)
    view_matrix: tuple[float, ...]  # pybullet, column-major 16
    projection_matrix: tuple[float, ...]  # pybullet, column-major 16
    intrinsics: np.ndarray  # (3, 3) K
    world_from_camera: np.ndarray  # (4, 4), OpenCV camera frame
    camera_from_world: np.ndarray  # (4, 4), its inverse

    @staticmethod
    def from_spec(spec: CameraSpec, width: int, height: int) -> "Camera":
        view = p.computeViewMatrix(spec.eye, spec.target, (0.0, 0.0, 1.0))
        proj = p.computeProjectionMatrixFOV(spec.fov_deg, width / height, spec.near, spec.far)
        fy = (height / 2) / math.tan(math.radians(spec.fov_deg) / 2)
        k = np.array([[fy, 0.0, (width - 1) / 2], [0.0, fy, (height - 1) / 2], [0.0, 0.0, 1.0]])
        gl_from_world = np.asarray(view, dtype=np.float64).reshape(4, 4, order="F")
        camera_from_world = _GL_TO_CV @ gl_from_world
        return Camera(
            width=width, height=height, fov_deg=spec.fov_deg, near=spec.near, far=spec.far,
            eye=np.asarray(spec.eye, dtype=np.float64), view_matrix=tuple(view), projection_matrix=tuple(proj),
            intrinsics=k, world_from_camera=np.linalg.inv(camera_from_world), camera_from_world=camera_from_world,
        )

    def depth_from_zbuffer(self, zbuffer: np.ndarray) -> np.ndarray:
        z = np.asarray(zbuffer, dtype=np.float64)
        return (self.far * self.near / (self.far - (self.far - self.near) * z)).astype(np.float32)

    def pixel_from_uv(self, u: float, v: float) -> tuple[float, float]:
        return u / 1000.0 * self.width - 0.5, v / 1000.0 * self.height - 0.5

    def project(self, points: np.ndarray) -> np.ndarray:
        """World points (N, 3) -> (N, 2) normalised (u, v), unclipped; points behind the camera give nan."""
        pts = np.atleast_2d(np.asarray(points, dtype=np.float64))
        cam = (self.camera_from_world @ np.c_[pts, np.ones(len(pts))].T).T[:, :3]
        k = self.intrinsics
        with np.errstate(divide="ignore", invalid="ignore"):
            col = k[0, 0] * cam[:, 0] / cam[:, 2] + k[0, 2]
            row = k[1, 1] * cam[:, 1] / cam[:, 2] + k[1, 2]
        uv = np.c_[(col + 0.5) / self.width * 1000.0, (row + 0.5) / self.height * 1000.0]
        uv[cam[:, 2] <= 0] = np.nan
        return uv

    def ray(self, u: float, v: float) -> np.ndarray:
        """Unit direction (world) of the ray through normalised (u, v)."""
        col, row = self.pixel_from_uv(u, v)
        k = self.intrinsics
        d_cam = np.array([(col - k[0, 2]) / k[0, 0], (row - k[1, 2]) / k[1, 1], 1.0])
        d = self.world_from_camera[:3, :3] @ d_cam
        return d / np.linalg.norm(d)

    def unproject(self, u: float, v: float, depth: float) -> np.ndarray:
        """The world point at normalised (u, v) whose depth (along the optical axis) is ``depth`` metres."""
        col, row = self.pixel_from_uv(u, v)
        k = self.intrinsics
        cam = np.array([(col - k[0, 2]) / k[0, 0] * depth, (row - k[1, 2]) / k[1, 1] * depth, depth, 1.0])
        return (self.world_from_camera @ cam)[:3]
