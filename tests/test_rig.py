"""Studio rig, phone camera, handheld motion, sensor noise and contact sheets."""

from __future__ import annotations

import numpy as np
import pytest

from liplab.errors import InputError
from liplab.render.sensor import sensor_noise
from liplab.synth.rig import (SENSORS, STEREO_PAIRS, STUDIO_CAMERAS, contact_sheet, handheld_track, phone_camera,
                              studio_rig)

TARGET = np.array([0.5, -1.0, 2.0])


def _centre(cam):
    return np.array([cam.K[0, 2], cam.K[1, 2]])


def test_studio_rig_names_and_look_at_target():
    rig = studio_rig(TARGET, distance=60.0)
    assert tuple(rig) == STUDIO_CAMERAS and len(rig) == 11
    for name, cam in rig.items():
        assert cam.name == name
        cam.check()  # proper rotation, valid K
        assert np.allclose(cam.R @ cam.R.T, np.eye(3), atol=1e-9) and np.linalg.det(cam.R) > 0
        np.testing.assert_allclose(cam.project(TARGET), _centre(cam), atol=1e-6)
        assert cam.world_to_camera(TARGET)[2] > 0  # in front
        assert np.isclose(np.linalg.norm(cam.center - TARGET), 60.0, rtol=0.01)
        # world up appears up in the image (image y decreases)
        assert cam.project(TARGET + [0, 1.0, 0])[1] < cam.project(TARGET)[1]
        assert cam.center[2] > TARGET[2]  # all in front of the face (which looks toward +Z)
    assert (rig["mono"].width, rig["mono"].height) == (640, 480)


def test_studio_rig_geometry_of_pairs():
    d = 60.0
    rig = studio_rig(TARGET, distance=d, size=(800, 600))
    assert all((c.width, c.height) == (800, 600) for n, c in rig.items() if n != "mono")
    for a, b in STEREO_PAIRS:
        ca, cb = rig[a], rig[b]
        base = np.linalg.norm(ca.center - cb.center)
        expect = 0.14 * d if a.startswith("lips") else 0.2 * d
        assert np.isclose(base, expect, rtol=1e-6)
        # "a" is the left camera: b's centre lies at positive camera-x of a
        assert ca.world_to_camera(cb.center)[0] > 0
        # convergence angle of a sensible stereo pair: 5..15 degrees
        va, vb = TARGET - ca.center, TARGET - cb.center
        ang = np.degrees(np.arccos(va @ vb / np.linalg.norm(va) / np.linalg.norm(vb)))
        assert 5 < ang < 15
    up = rig["lips_upper_a"].center[1] - TARGET[1]
    down = rig["lips_lower_a"].center[1] - TARGET[1]
    assert up > 0.3 * d and down < -0.25 * d
    # lip cameras are zoomed: 3x the focal length of the face cameras
    assert rig["lips_upper_a"].K[0, 0] > 3 * rig["face_front_a"].K[0, 0]
    assert rig["face_left_a"].center[0] > TARGET[0] + 0.5 * d  # subject's left is +X
    assert rig["face_right_a"].center[0] < TARGET[0] - 0.5 * d
    # face pairs look at face_target when given
    ft = TARGET + [0, 3.0, 0]
    rig2 = studio_rig(TARGET, face_target=ft)
    np.testing.assert_allclose(rig2["face_front_a"].project(ft), _centre(rig2["face_front_a"]), atol=1e-6)
    np.testing.assert_allclose(rig2["lips_upper_a"].project(TARGET), _centre(rig2["lips_upper_a"]), atol=1e-6)


def test_studio_rig_bad_input():
    with pytest.raises(InputError, match="target"):
        studio_rig([0, 1])
    with pytest.raises(InputError, match="distance"):
        studio_rig(TARGET, distance=-1)
    with pytest.raises(InputError, match="size"):
        studio_rig(TARGET, mono_size=(2, 2))


def test_phone_camera_is_wider_lower_res_handheld_and_deterministic():
    a = phone_camera(TARGET, np.random.default_rng(4))
    b = phone_camera(TARGET, np.random.default_rng(4))
    c = phone_camera(TARGET, np.random.default_rng(5))
    assert np.array_equal(a.R, b.R) and np.array_equal(a.K, b.K)
    assert not np.array_equal(a.R, c.R)
    assert (a.width, a.height) == (480, 360)
    a.check()
    mono = studio_rig(TARGET)["mono"]
    hfov = lambda cam: 2 * np.degrees(np.arctan(cam.width / 2 / cam.K[0, 0]))  # noqa: E731
    assert hfov(a) > 50 and hfov(a) > 1.5 * hfov(mono)
    p = a.project(TARGET)
    assert 0.3 * a.width < p[0] < 0.7 * a.width and 0.3 * a.height < p[1] < 0.7 * a.height
    assert 25 < np.linalg.norm(a.center - TARGET) < 35
    with pytest.raises(InputError, match="random generator"):
        phone_camera(TARGET, None)


def test_handheld_track_is_smooth_and_deterministic():
    cam = phone_camera(TARGET, np.random.default_rng(0))
    track = handheld_track(cam, 60, np.random.default_rng(1), rot_deg=1.5, trans_cm=0.8)
    again = handheld_track(cam, 60, np.random.default_rng(1), rot_deg=1.5, trans_cm=0.8)
    assert len(track) == 60
    C = np.array([c.center for c in track])
    assert np.array_equal(C, np.array([c.center for c in again]))
    for c in track:
        c.check()
    rms = np.sqrt(((C - cam.center) ** 2).sum(1).mean())
    assert 0.4 < rms < 2.0
    step = np.linalg.norm(np.diff(C, axis=0), axis=1)
    assert step.max() < 0.5 * rms  # smooth, not white jitter
    with pytest.raises(InputError):
        handheld_track(cam, 0, np.random.default_rng(0))


def test_sensor_noise_statistics_clipping_and_determinism():
    x = np.full((200, 300), 0.4, np.float32)
    read, shot = 0.01, 0.004
    y = sensor_noise(x, np.random.default_rng(0), read_sigma=read, shot_scale=shot)
    assert y.dtype == np.float32 and y.shape == x.shape
    assert abs(float(y.mean()) - 0.4) < 1e-3
    assert np.isclose(y.std(), np.sqrt(shot * 0.4 + read ** 2), rtol=0.03)
    assert np.array_equal(y, sensor_noise(x, np.random.default_rng(0), read_sigma=read, shot_scale=shot))
    dark = sensor_noise(np.zeros((50, 50), np.float32), np.random.default_rng(0), read_sigma=0.05, shot_scale=0)
    assert dark.min() == 0.0 and dark.max() <= 1.0
    assert SENSORS["phone"]["noise_sigma"] > 2 * SENSORS["studio"]["noise_sigma"]
    with pytest.raises(InputError):
        sensor_noise(x, np.random.default_rng(0), read_sigma=-1, shot_scale=0)


def test_contact_sheet_writes_png_atomically(tmp_path):
    imgs = [np.zeros((30, 40, 3), np.uint8), np.full((30, 40), 0.5), np.full((20, 40, 3), 200, np.uint8)]
    out = contact_sheet(imgs, ["a", "b", "c"], tmp_path / "sheet.png", cols=2)
    assert out == tmp_path / "sheet.png"
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sheet.png"]  # no temp files left
    with pytest.raises(InputError, match="titles"):
        contact_sheet(imgs, ["a"], tmp_path / "x.png")
    with pytest.raises(InputError, match="png"):
        contact_sheet(imgs, ["a", "b", "c"], tmp_path / "x.jpg")
    with pytest.raises(InputError, match="already exists"):
        contact_sheet(imgs, ["a", "b", "c"], out, overwrite=False)
