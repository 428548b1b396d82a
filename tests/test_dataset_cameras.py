"""OpenCV camera <-> UsdGeom.Camera: exact round trip, and USD's own projection agrees with OpenCV's."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pxr import Gf, Usd, UsdGeom
from scipy.spatial.transform import Rotation

from liplab.camera import PinholeCamera
from liplab.dataset import Take
from liplab.dataset.cameras import camera_from_usd, camera_to_usd
from liplab.errors import InputError


def _random_camera(seed: int) -> PinholeCamera:
    rng = np.random.default_rng(seed)
    R = Rotation.random(random_state=seed).as_matrix()
    w, h = int(rng.integers(64, 4000)), int(rng.integers(64, 3000))
    fx = rng.uniform(100, 8000)
    K = np.array([[fx, 0, w / 2 + rng.uniform(-50, 50)], [0, fx * rng.uniform(0.9, 1.1), h / 2 + rng.uniform(-50, 50)],
                  [0, 0, 1]])
    return PinholeCamera(K=K, R=R, t=rng.uniform(-200, 200, 3), width=w, height=h,
                         dist=rng.uniform(-0.1, 0.1, 5), name="cam0")


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_camera_round_trip_1e9(seed):
    cam = _random_camera(seed)
    stage = Usd.Stage.CreateInMemory()
    camera_to_usd(stage, "/Cams/cam0", cam)
    back = camera_from_usd(stage.GetPrimAtPath("/Cams/cam0"))
    assert np.abs(back.K - cam.K).max() < 1e-9
    assert np.abs(back.R - cam.R).max() < 1e-9
    assert np.abs(back.t - cam.t).max() < 1e-9
    assert np.array_equal(back.dist, cam.dist) and (back.width, back.height) == (cam.width, cam.height)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_usd_projection_matches_opencv(seed):
    """Oracle: USD's own frustum (Gf.Camera from the float lens attributes + transform) projects world
    points to the same pixels as the OpenCV camera (distortion aside)."""
    cam = _random_camera(seed)
    cam.dist = np.zeros(5)
    stage = Usd.Stage.CreateInMemory()
    gf_cam = camera_to_usd(stage, "/cam0", cam).GetCamera(Usd.TimeCode.Default())
    rng = np.random.default_rng(seed)
    # points in front of the camera, spread over the image
    px = rng.uniform([0, 0], [cam.width, cam.height], (20, 2))
    depth = rng.uniform(20, 300, 20)
    rays = np.concatenate([px, np.ones((20, 1))], 1) @ np.linalg.inv(cam.K).T
    X = ((rays * depth[:, None]) - cam.t) @ cam.R  # camera -> world
    expected = cam.project(X)
    proj = np.array(gf_cam.frustum.ComputeProjectionMatrix())
    view = np.array(gf_cam.frustum.ComputeViewMatrix())
    hom = np.concatenate([X, np.ones((20, 1))], 1) @ view @ proj  # USD: row vectors
    ndc = hom[:, :2] / hom[:, 3:4]
    usd_px = np.stack([(ndc[:, 0] + 1) / 2 * cam.width, (1 - ndc[:, 1]) / 2 * cam.height], 1)
    assert np.abs(usd_px - expected).max() < 2e-3 * max(cam.width, cam.height) / 1000 + 1e-2


def test_camera_in_take_and_dcc_units(tmp_path):
    cam = PinholeCamera.look_at([0, 10, 60], [0, 0, 0], fx=1000, width=640, height=480, name="mono")
    take = Take.create(tmp_path / "T.usdc", fps=30)
    take.write_camera(cam)
    take.save()
    t = Take.open(tmp_path / "T.usdc")
    back = t.read_camera("mono")
    assert np.abs(back.R - cam.R).max() < 1e-12 and np.abs(back.t - cam.t).max() < 1e-12
    stage = Usd.Stage.Open(str(tmp_path / "T.usdc"))
    usd = UsdGeom.Camera(stage.GetPrimAtPath("/Take/Capture/Cameras/mono"))
    # 36 mm filmback: focal length in mm (tenths of a cm scene unit) = fx * 36 / width
    assert usd.GetFocalLengthAttr().Get() == pytest.approx(1000 * 36 / 640)
    assert usd.GetHorizontalApertureAttr().Get() == pytest.approx(36)
    assert usd.GetVerticalApertureAttr().Get() == pytest.approx(27)
    world = usd.ComputeLocalToWorldTransform(Usd.TimeCode.Default())
    assert np.allclose(list(world.ExtractTranslation()), [0, 10, 60])
    # USD cameras look down -Z: the view direction in world is towards the target
    fwd = world.TransformDir(Gf.Vec3d(0, 0, -1))
    assert np.allclose(np.array(fwd) / np.linalg.norm(fwd), -np.array([0, 10, 60]) / np.linalg.norm([0, 10, 60]))
    assert world.GetOrthonormalized() is not None and usd.GetClippingRangeAttr().Get()[0] > 0


def test_edited_lens_is_detected_and_foreign_cameras(tmp_path):
    cam = PinholeCamera.look_at([0, 0, 50], [0, 0, 0], fx=800, width=640, height=480, name="mono")
    stage = Usd.Stage.CreateInMemory()
    usd = camera_to_usd(stage, "/mono", cam)
    usd.GetFocalLengthAttr().Set(80.0)  # someone changed the lens in a DCC tool
    with pytest.raises(InputError, match="disagree"):
        camera_from_usd(usd.GetPrim())
    # a camera from another tool: only USD lens attributes and liplab:imageSize
    other = UsdGeom.Camera.Define(stage, "/other")
    other.CreateFocalLengthAttr(50.0)
    other.CreateHorizontalApertureAttr(36.0)
    other.CreateVerticalApertureAttr(24.0)
    other.CreateHorizontalApertureOffsetAttr(0.0)
    other.CreateVerticalApertureOffsetAttr(0.0)
    with pytest.raises(InputError, match="imageSize"):
        camera_from_usd(other.GetPrim())
    from pxr import Sdf

    other.GetPrim().CreateAttribute("liplab:imageSize", Sdf.ValueTypeNames.Int2).Set(Gf.Vec2i(1200, 800))
    c = camera_from_usd(other.GetPrim())
    assert c.K[0, 0] == pytest.approx(50 / 36 * 1200) and c.K[1, 1] == pytest.approx(50 / 24 * 800)
    assert np.allclose(c.R, np.diag([1, -1, -1]))  # USD identity camera looks down -Z with +Y up
    with pytest.raises(InputError, match="not a UsdGeom.Camera"):
        camera_from_usd(stage.DefinePrim("/notacam"))
