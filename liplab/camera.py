"""Pinhole cameras in the OpenCV convention, shared by every stage.

World units are centimetres, world up is +Y and the subject faces +Z. A camera
maps a world point X to camera coordinates ``x = R @ X + t`` (OpenCV: camera
looks down +z, image y points down) and to pixels by ``K``. Lens distortion
(OpenCV's 5-vector ``k1 k2 p1 p2 k3``) is kept for imported cameras; liplab's
own renderer uses distortion-free cameras. Conversion to and from
``UsdGeom.Camera`` lives in :mod:`liplab.dataset.cameras`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from liplab.errors import InputError


@dataclass
class PinholeCamera:
    """OpenCV pinhole camera.

    Attributes:
        K: (3, 3) intrinsics in pixels.
        R: (3, 3) world-to-camera rotation (proper, orthonormal).
        t: (3,) world-to-camera translation in cm.
        width, height: image size in pixels.
        dist: (5,) OpenCV distortion coefficients (zeros for an ideal lens).
        name: camera id.
    """

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    name: str = "cam"

    def __post_init__(self):
        self.K = np.asarray(self.K, dtype=np.float64).reshape(3, 3)
        self.R = np.asarray(self.R, dtype=np.float64).reshape(3, 3)
        self.t = np.asarray(self.t, dtype=np.float64).reshape(3)
        self.dist = np.asarray(self.dist, dtype=np.float64).reshape(-1)
        self.width = int(self.width)
        self.height = int(self.height)
        self.check()

    def check(self, tol: float = 1e-6) -> None:
        """Raise :class:`InputError` for non-finite values, a non-orthonormal R or a bad K."""
        for nm, arr in (("K", self.K), ("R", self.R), ("t", self.t), ("dist", self.dist)):
            if not np.all(np.isfinite(arr)):
                raise InputError(f"camera {self.name}: {nm} has NaN or Inf entries")
        err = np.abs(self.R @ self.R.T - np.eye(3)).max()
        if err > tol or np.linalg.det(self.R) < 0:
            raise InputError(f"camera {self.name}: R is not a proper rotation (|RR^T - I| = {err:.2e}, "
                             f"det = {np.linalg.det(self.R):+.3f})")
        if self.K[0, 0] <= 0 or self.K[1, 1] <= 0 or abs(self.K[2, 2] - 1) > 1e-12 or np.any(self.K[2, :2] != 0):
            raise InputError(f"camera {self.name}: K must be [[fx,s,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0")
        if self.width <= 0 or self.height <= 0:
            raise InputError(f"camera {self.name}: image size must be positive, got {self.width}x{self.height}")
        if self.dist.size not in (4, 5, 8, 12, 14):
            raise InputError(f"camera {self.name}: distortion must have 4, 5, 8, 12 or 14 coefficients")

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in world coordinates (cm)."""
        return -self.R.T @ self.t

    def world_to_camera(self, X: np.ndarray) -> np.ndarray:
        """(..., 3) world points → (..., 3) camera coordinates."""
        return X @ self.R.T + self.t

    def project(self, X: np.ndarray) -> np.ndarray:
        """(..., 3) world points (cm) → (..., 2) pixel coordinates (distortion ignored)."""
        Xc = self.world_to_camera(np.asarray(X, dtype=np.float64))
        z = Xc[..., 2:3]
        uv = Xc[..., :2] / z
        return uv @ self.K[:2, :2].T + self.K[:2, 2]

    def rays(self, pixels: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Origins and unit directions (world) of rays through pixel centres.

        Args:
            pixels: (..., 2) pixel coordinates; default every pixel centre, (H, W, 2).
        Returns:
            origins (..., 3), directions (..., 3).
        """
        if pixels is None:
            u, v = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
            pixels = np.stack([u, v], axis=-1)
        pixels = np.asarray(pixels, dtype=np.float64)
        Kinv = np.linalg.inv(self.K)
        homog = np.concatenate([pixels, np.ones(pixels.shape[:-1] + (1,))], axis=-1)
        d_cam = homog @ Kinv.T
        d_world = d_cam @ self.R  # R^T applied to row vectors
        d_world /= np.linalg.norm(d_world, axis=-1, keepdims=True)
        origins = np.broadcast_to(self.center, d_world.shape)
        return origins, d_world

    @staticmethod
    def look_at(eye, target, up=(0.0, 1.0, 0.0), *, fx: float, fy: float | None = None, width: int, height: int,
                cx: float | None = None, cy: float | None = None, name: str = "cam") -> "PinholeCamera":
        """Camera at ``eye`` (cm) looking at ``target``, world ``up`` appearing upward in the image."""
        eye = np.asarray(eye, float)
        fwd = np.asarray(target, float) - eye
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, np.asarray(up, float))
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        R = np.stack([right, down, fwd])  # rows: camera x (right), y (down), z (forward) in world
        t = -R @ eye
        K = np.array([[fx, 0.0, width / 2 if cx is None else cx],
                      [0.0, fx if fy is None else fy, height / 2 if cy is None else cy],
                      [0.0, 0.0, 1.0]])
        return PinholeCamera(K=K, R=R, t=t, width=width, height=height, name=name)


def triangulate(cameras: list[PinholeCamera], pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points seen by several calibrated cameras, by linear (DLT) triangulation in least squares.

    Args:
        cameras: C cameras (distortion ignored: liplab's own cameras have none).
        pixels: (C, N, 2) pixel positions of N points in each camera; NaN where a camera did not
            see (or did not detect) a point.
    Returns:
        points (N, 3) in world cm (NaN where fewer than two cameras saw the point) and the RMS
        reprojection error (N,) in pixels.

    Each view adds the two rows ``x P_3 - P_1`` and ``y P_3 - P_2`` of the homogeneous system
    ``A X = 0`` (Hartley & Zisserman §12.2), scaled by the camera's focal length so that every view
    weighs by its pixel error; the solution is the last right singular vector, batched over points.
    """
    pixels = np.asarray(pixels, dtype=np.float64)
    if pixels.ndim != 3 or pixels.shape[0] != len(cameras) or pixels.shape[2] != 2:
        raise InputError(f"triangulate: pixels must be (cameras, points, 2) with {len(cameras)} cameras, "
                         f"got {pixels.shape}")
    P = np.stack([cam.K @ np.hstack([cam.R, cam.t[:, None]]) for cam in cameras])        # (C, 3, 4)
    seen = np.isfinite(pixels).all(axis=2)                                                  # (C, N)
    x = np.where(seen[..., None], pixels, 0.0)
    w = seen / np.array([cam.K[0, 0] for cam in cameras])[:, None]                         # (C, N)
    rows = np.concatenate([x[..., :1, None] * P[:, None, 2:3] - P[:, None, 0:1],
                           x[..., 1:2, None] * P[:, None, 2:3] - P[:, None, 1:2]], axis=2)  # (C, N, 2, 4)
    A = (rows * w[..., None, None]).transpose(1, 0, 2, 3).reshape(pixels.shape[1], -1, 4)  # (N, 2C, 4)
    _, _, Vt = np.linalg.svd(A)
    Xh = Vt[:, -1]
    enough = seen.sum(axis=0) >= 2
    with np.errstate(divide="ignore", invalid="ignore"):
        X = Xh[:, :3] / Xh[:, 3:4]
    X[~enough] = np.nan
    proj = np.stack([cam.project(X) for cam in cameras])                                  # (C, N, 2)
    sq = np.where(seen, ((proj - pixels) ** 2).sum(axis=2), 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(sq.sum(axis=0) / seen.sum(axis=0))
    rms[~enough] = np.nan
    return X, rms
