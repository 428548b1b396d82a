"""OpenCV pinhole cameras <-> ``UsdGeom.Camera``.

Two representations are authored on every camera prim, so that the camera is
both right in DCC tools and exact for liplab:

* USD's own lens and transform: ``focalLength``, ``horizontalAperture`` /
  ``verticalAperture`` and their offsets (principal point), ``clippingRange``,
  and a double-precision ``xformOp:transform`` (camera-to-world). USD measures
  lens and filmback in tenths of a scene unit, i.e. millimetres in liplab's
  centimetre scenes; the filmback is chosen 36 mm wide (full-frame), so the
  focal length a DCC tool shows is the 35 mm-equivalent one. These are float
  attributes (USD's schema), good to ~1e-7 relative.
* The exact OpenCV calibration as double ``liplab:`` attributes: ``liplab:K``
  (matrix3d, row-major as in OpenCV), ``liplab:dist`` (double[]) and
  ``liplab:imageSize`` (int2, width height). Reading uses these (and the double
  transform), so K, R, t round-trip to ~1e-15; the float lens attributes are
  checked against them, which catches a camera edited in another tool.

Axes: OpenCV cameras look down +z with +y down the image; USD cameras look
down -Z with +Y up. With ``F = diag(1, -1, -1)`` the USD camera-to-world matrix
(column-vector form) is ``[[R^T F, -R^T t], [0, 1]]``; USD stores matrices for
row vectors, i.e. transposed.
"""

from __future__ import annotations

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, Vt

from liplab.camera import PinholeCamera
from liplab.errors import InputError

SENSOR_WIDTH_MM = 36.0
CLIPPING_RANGE_CM = (1.0, 10000.0)
_FLIP = np.diag([1.0, -1.0, -1.0])  # OpenCV camera axes <-> USD camera axes
_LENS_RTOL = 1e-4  # USD lens attributes are float32


def camera_to_world_usd(cam: PinholeCamera) -> np.ndarray:
    """(4, 4) USD camera-to-world matrix in column-vector form (transpose it for Gf)."""
    M = np.eye(4)
    M[:3, :3] = cam.R.T @ _FLIP
    M[:3, 3] = -cam.R.T @ cam.t
    return M


def lens_from_K(K: np.ndarray, width: int, height: int, sensor_width_mm: float = SENSOR_WIDTH_MM) -> dict:
    """USD lens/filmback values (mm) equivalent to OpenCV ``K`` for a ``width`` x ``height`` image."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    pitch = sensor_width_mm / width  # mm per pixel along x
    aspect = fx / fy  # non-square pixels stretch the vertical filmback
    return {
        "focalLength": fx * pitch,
        "horizontalAperture": width * pitch,
        "verticalAperture": height * pitch * aspect,
        # offsets move the filmback centre: +x right, +y up (USD); OpenCV's cx/cy are in pixels, y down.
        "horizontalApertureOffset": (width / 2.0 - cx) * pitch,
        "verticalApertureOffset": (cy - height / 2.0) * pitch * aspect,
    }


def K_from_lens(lens: dict, width: int, height: int) -> np.ndarray:
    """Inverse of :func:`lens_from_K`."""
    f, ha, va = lens["focalLength"], lens["horizontalAperture"], lens["verticalAperture"]
    ho, vo = lens["horizontalApertureOffset"], lens["verticalApertureOffset"]
    fx = f / ha * width
    fy = f / va * height
    cx = width / 2.0 - ho / ha * width
    cy = height / 2.0 + vo / va * height
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def camera_to_usd(stage: Usd.Stage, prim_path: str | Sdf.Path, cam: PinholeCamera) -> UsdGeom.Camera:
    """Define (or update) a ``UsdGeom.Camera`` at ``prim_path`` from an OpenCV camera."""
    cam.check()
    usd_cam = UsdGeom.Camera.Define(stage, Sdf.Path(str(prim_path)))
    usd_cam.CreateProjectionAttr().Set(UsdGeom.Tokens.perspective)
    for key, value in lens_from_K(cam.K, cam.width, cam.height).items():
        getattr(usd_cam, f"Create{key[0].upper()}{key[1:]}Attr")().Set(float(value))
    usd_cam.CreateClippingRangeAttr().Set(Gf.Vec2f(*CLIPPING_RANGE_CM))
    xf = UsdGeom.Xformable(usd_cam.GetPrim())
    xf.ClearXformOpOrder()
    op = xf.AddTransformOp(UsdGeom.XformOp.PrecisionDouble)
    op.Set(Gf.Matrix4d(camera_to_world_usd(cam).T.tolist()))
    prim = usd_cam.GetPrim()
    prim.CreateAttribute("liplab:K", Sdf.ValueTypeNames.Matrix3d).Set(Gf.Matrix3d(cam.K.tolist()))
    prim.CreateAttribute("liplab:dist", Sdf.ValueTypeNames.DoubleArray).Set(
        Vt.DoubleArray.FromNumpy(np.ascontiguousarray(cam.dist, dtype=np.float64)))
    prim.CreateAttribute("liplab:imageSize", Sdf.ValueTypeNames.Int2).Set(Gf.Vec2i(cam.width, cam.height))
    return usd_cam


def camera_from_usd(prim: Usd.Prim) -> PinholeCamera:
    """OpenCV camera from a ``UsdGeom.Camera`` prim written by :func:`camera_to_usd` (or any USD camera
    that carries ``liplab:imageSize``); InputError if it is not a usable pinhole camera."""
    name = prim.GetName()
    usd_cam = UsdGeom.Camera(prim)
    if not prim or not usd_cam:
        raise InputError(f"camera {name}: prim {prim.GetPath()} is not a UsdGeom.Camera (no calibration)")
    if usd_cam.GetProjectionAttr().Get() not in (None, UsdGeom.Tokens.perspective):
        raise InputError(f"camera {name}: only perspective cameras are supported")
    size_attr = prim.GetAttribute("liplab:imageSize")
    if not size_attr or size_attr.Get() is None:
        raise InputError(f"camera {name}: missing liplab:imageSize (image width and height)")
    width, height = (int(v) for v in size_attr.Get())
    lens = {key: usd_cam.GetPrim().GetAttribute(key).Get() for key in
            ("focalLength", "horizontalAperture", "verticalAperture", "horizontalApertureOffset",
             "verticalApertureOffset")}
    if any(v is None for v in lens.values()):
        raise InputError(f"camera {name}: lens attributes are incomplete")
    K_lens = K_from_lens({k: float(v) for k, v in lens.items()}, width, height)
    k_attr = prim.GetAttribute("liplab:K")
    if k_attr and k_attr.Get() is not None:
        K = np.array(k_attr.Get(), dtype=np.float64)
        # The float USD lens must agree with the exact K (skew is not representable in USD).
        scale = max(K[0, 0], K[1, 1])
        diff = np.abs(K_lens - K)
        diff[0, 1] = 0.0
        if diff.max() > _LENS_RTOL * scale:
            raise InputError(f"camera {name}: USD lens attributes disagree with liplab:K "
                             f"(fx {K_lens[0, 0]:.3f} vs {K[0, 0]:.3f} px); was it edited in another tool?")
    else:
        K = K_lens
    d_attr = prim.GetAttribute("liplab:dist")
    dist = np.asarray(d_attr.Get(), dtype=np.float64) if d_attr and d_attr.Get() is not None else np.zeros(5)
    M = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default()), dtype=np.float64).T
    if not np.all(np.isfinite(M)) or np.abs(M[3] - [0, 0, 0, 1]).max() > 1e-12:
        raise InputError(f"camera {name}: transform is not a rigid camera-to-world matrix")
    R = _FLIP @ M[:3, :3].T
    t = -R @ M[:3, 3]
    return PinholeCamera(K=K, R=R, t=t, width=width, height=height, dist=dist, name=name)
