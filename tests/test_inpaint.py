"""Geometry-guided tattoo inpainting (liplab.inpaint, `liplab inpaint`): numerics, quality, CLI, bad input."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from liplab.errors import InputError
from liplab.inpaint.frame import block_quantile, harmonic_fill
from liplab.inpaint.texture import UVAtlas, push_pull, splat

RECIPE = Path(__file__).resolve().parents[1] / "datasets" / "default.toml"


# ---------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="session")
def quick_s1(tmp_path_factory) -> Path:
    """A 1-subject quick synthetic dataset (S1: reference + 5 tattooed studio takes), generated once."""
    from liplab.synth.generate import generate

    out = tmp_path_factory.mktemp("inpaint") / "quick"
    generate(RECIPE, out, profile="quick", subjects=["S1"])
    return out


@pytest.fixture
def dataset(quick_s1, tmp_path) -> Path:
    """A private copy of the session dataset (tests below write into it)."""
    dst = tmp_path / "ds"
    shutil.copytree(quick_s1, dst)
    return dst


def _texture_fn(u, v):
    """A smooth RGB test pattern on UV space, values in (0.1, 0.9)."""
    return np.stack([0.5 + 0.3 * np.sin(6 * u) * np.cos(4 * v), 0.4 + 0.2 * u, 0.3 + 0.25 * np.cos(5 * v + u)],
                    axis=-1)


# ---------------------------------------------------------------------------------------------- texture space
def test_splat_push_pull_round_trip():
    """Dense samples of a smooth texture splatted into an atlas give the texture back at the texels."""
    atlas = UVAtlas(0.2, 0.1, 0.8, 0.5, 96, 64)
    rng = np.random.default_rng(0)
    uv = rng.uniform([0.2, 0.1], [0.8, 0.5], size=(60000, 2))
    acc, wsum = splat(atlas, uv, _texture_fn(uv[:, 0], uv[:, 1]))
    tex = push_pull(acc, wsum)
    col, row = np.meshgrid(np.arange(atlas.width), np.arange(atlas.height))
    uc = atlas.u0 + (col + 0.5) / atlas.width * (atlas.u1 - atlas.u0)
    vc = atlas.v1 - (row + 0.5) / atlas.height * (atlas.v1 - atlas.v0)
    truth = _texture_fn(uc, vc)
    inner = (slice(2, -2), slice(2, -2))
    assert np.abs(tex[inner] - truth[inner]).max() < 0.02
    # the atlas's own mapping and sample_texture agree: texel centres read back their value
    from liplab.render.texture import sample_texture

    back = sample_texture(tex, atlas.to_unit(np.stack([uc, vc], -1).reshape(-1, 2))).reshape(tex.shape)
    assert np.abs(back - tex).max() < 1e-5


def test_push_pull_fills_holes_and_keeps_observed_texels():
    rng = np.random.default_rng(1)
    H, W = 40, 50
    val = rng.uniform(0.2, 0.8, (H, W, 3))
    w = np.ones((H, W))
    w[10:25, 15:40] = 0.0                     # a hole
    tex = push_pull(val * w[..., None], w)
    seen = w > 0
    assert np.allclose(tex[seen], val[seen], atol=1e-6)
    assert np.isfinite(tex).all()
    hole = tex[~seen]
    assert hole.min() >= val.min() - 1e-6 and hole.max() <= val.max() + 1e-6
    with pytest.raises(InputError):
        push_pull(np.zeros((4, 4, 3)), np.zeros((4, 4)))


def test_uv_atlas_rejects_bad_boxes():
    with pytest.raises(InputError):
        UVAtlas(0.5, 0.0, 0.5, 1.0, 10, 10)
    with pytest.raises(InputError):
        UVAtlas(0.0, 0.0, 1.0, 1.0, 0, 10)


# ---------------------------------------------------------------------------------------------- numerics
def test_harmonic_fill_reproduces_linear_functions():
    h, w = 24, 30
    yy, xx = np.mgrid[:h, :w]
    k = (yy * w + xx).ravel()
    v = np.stack([2.0 * xx + 3.0 * yy + 1.0, xx - 0.5 * yy], -1).reshape(-1, 2)
    known = np.ones(h * w, bool)
    known[((yy > 5) & (yy < 15) & (xx > 4) & (xx < 22)).ravel()] = False
    out = harmonic_fill(k, h, w, known, np.where(known[:, None], v, 0.0))
    assert np.abs(out - v).max() < 1e-3
    assert np.array_equal(out[known], v[known].astype(np.float32))


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000))
def test_harmonic_fill_obeys_the_maximum_principle(seed):
    rng = np.random.default_rng(seed)
    h, w = 16, 20
    k = np.flatnonzero(rng.uniform(size=h * w) < 0.8)     # an irregular region
    known = rng.uniform(size=len(k)) < 0.5
    vals = rng.normal(size=(len(k), 1))
    out = harmonic_fill(k, h, w, known, np.where(known[:, None], vals, 0.0))
    if known.any():
        assert out.min() >= vals[known].min() - 1e-4 and out.max() <= vals[known].max() + 1e-4
    assert np.isfinite(out).all()


def test_harmonic_fill_does_not_cross_cut_edges():
    """Two halves separated by a coordinate jump: the unknowns of each half follow their own side."""
    h, w = 10, 20
    yy, xx = np.mgrid[:h, :w]
    k = (yy * w + xx).ravel()
    side = (xx.ravel() >= 10).astype(float)
    vals = side[:, None] * 1.0                               # 0 on the left, 1 on the right
    known = np.ones(h * w, bool)
    known[(xx.ravel() >= 8) & (xx.ravel() <= 11) & (yy.ravel() > 2) & (yy.ravel() < 7)] = False
    coords = side[:, None] * 100.0
    out = harmonic_fill(k, h, w, known, np.where(known[:, None], vals, 0.5), coords, np.array([1.0]))
    assert np.allclose(out[:, 0], side, atol=1e-5)


def test_block_quantile_ignores_small_dark_marks():
    rng = np.random.default_rng(2)
    h, w = 40, 60
    rows, cols = (a.ravel() for a in np.mgrid[:h, :w])
    base = 0.01 * cols                                      # a gentle shading ramp
    marks = rng.uniform(size=h * w) < 0.3
    vals = (base - 1.0 * marks)[:, None]
    est = block_quantile(rows, cols, vals, np.ones(h * w, bool), 8)
    assert np.abs(est[:, 0] - base).max() < 0.12


# ---------------------------------------------------------------------------------------------- one frame
def test_inpaint_frame_on_the_synthetic_world(quick_s1):
    """One tattooed frame: big PSNR gain in the lips, pixels outside the lip region untouched."""
    import cv2

    from liplab.dataset import Dataset
    from liplab.dataset.images import read_image
    from liplab.inpaint import InpaintParams, build_reference_texture, inpaint_frame
    from liplab.inpaint.evaluate import masked_psnr

    subj = Dataset.open(quick_s1).subject("S1")
    ref = subj.read_reference()
    rt = subj.take("reference")
    tex = build_reference_texture(read_image(rt.assets("mono", "frame")[0]), ref["points"], ref["faces"],
                                  ref["uv"], ref["lip_vertices"], rt.read_camera("mono"))
    assert 0.3 < tex.coverage <= 1.0 and np.isfinite(tex.texture).all()
    take = subj.take("train_04_speech")
    f = 5
    img = read_image(take.assets("mono", "frame")[f])
    res = inpaint_frame(img, take.read_mesh("GroundTruth", f, f + 1)[0], ref["faces"], ref["uv"],
                        ref["lip_vertices"], take.read_camera("mono"), tex, InpaintParams())
    stem = f"train_04_speech_{f:05d}.png"
    clean = read_image(quick_s1 / "S1" / "truth" / "clean" / "mono" / stem)
    labels = cv2.imread(str(quick_s1 / "S1" / "truth" / "labels" / "mono" / stem), cv2.IMREAD_UNCHANGED)
    lips = np.isin(labels, (2, 3))
    assert masked_psnr(clean, res.image, lips) > masked_psnr(clean, img, lips) + 6
    assert np.array_equal(res.image[~res.lip], img[~res.lip])
    assert res.ink.max() > 0 and (res.alpha[~res.lip] == 0).all()


def test_inpaint_frame_rejects_bad_input(quick_s1):
    from liplab.dataset import Dataset
    from liplab.dataset.images import read_image
    from liplab.inpaint import build_reference_texture, inpaint_frame

    subj = Dataset.open(quick_s1).subject("S1")
    ref = subj.read_reference()
    rt = subj.take("reference")
    cam = rt.read_camera("mono")
    img = read_image(rt.assets("mono", "frame")[0])
    args = (ref["points"], ref["faces"], ref["uv"], ref["lip_vertices"], cam)
    tex = build_reference_texture(img, *args)
    with pytest.raises(InputError, match="camera mono is 320x240"):
        inpaint_frame(img[:200], *args, tex)
    with pytest.raises(InputError, match="NaN"):
        bad = ref["points"].copy()
        bad[0] = np.nan
        inpaint_frame(img, bad, *args[1:], tex)
    with pytest.raises(InputError, match="lip vertex mask"):
        inpaint_frame(img, ref["points"], ref["faces"], ref["uv"], ref["lip_vertices"][:10], cam, tex)
    with pytest.raises(InputError, match="behind the camera"):
        inpaint_frame(img, ref["points"] + cam.R[2] * 1e4 * -1, *args[1:], tex)
    # lips out of view (principal point far away): the frame passes through unchanged
    from liplab.camera import PinholeCamera

    K = cam.K.copy()
    K[0, 2] += 5000
    away = PinholeCamera(K=K, R=cam.R, t=cam.t, width=cam.width, height=cam.height, name="mono")
    res = inpaint_frame(img, ref["points"], ref["faces"], ref["uv"], ref["lip_vertices"], away, tex)
    assert np.array_equal(res.image, img) and not res.lip.any()


# ---------------------------------------------------------------------------------------------- dataset + CLI
def test_cli_inpaints_tattooed_takes_and_reports_quality(dataset, cli):
    from liplab.dataset import Dataset
    from liplab.inpaint import report

    code, out, err = cli("inpaint", dataset)
    assert code == 0, err
    # only the training takes carry the tattoo (a test take is filmed as a real test video would be)
    assert "inpainted 48 frames of 4 takes" in out and "skipped 2 takes that are not tattooed" in out
    subj = Dataset.open(dataset).subject("S1")
    for name in subj.takes():
        take = subj.take(name)
        if name == "reference" or name.startswith("test_"):
            assert "frameInpainted" not in take.asset_kinds("mono")
            continue
        paths = take.assets("mono", "frameInpainted")
        assert len(paths) == take.num_frames and all(p.is_file() for p in paths)
        assert paths[0].parent == dataset / "S1" / "frames_inpainted" / "mono" / name
    assert not list((dataset / "S1" / "frames_inpainted" / "mono").glob(".*"))  # no temporary folders left

    text, table = report(dataset)
    assert "| geometry-guided (ours" in text and "PSNR" in text
    assert set(table.index) == {"raw", "telea", "ours"}
    assert (table["frames"] == 48).all()
    assert table.loc["ours", "psnr_db"] >= table.loc["raw", "psnr_db"] + 6
    assert table.loc["ours", "psnr_db"] >= table.loc["telea", "psnr_db"] + 3   # quick (320x240); ≥ 6 on default
    assert table.loc["ours", "ssim"] > table.loc["telea", "ssim"] > table.loc["raw", "ssim"]

    # existing results are only replaced with --overwrite
    code, out, err = cli("inpaint", dataset, "--takes", "train_01_rolling")
    assert code == 2 and "already has frameInpainted assets" in err and "--overwrite" in err
    assert err.count("\n") == 1
    code, out, err = cli("inpaint", dataset, "--takes", "train_01_rolling", "--overwrite")
    assert code == 0 and "inpainted 12 frames of 1 takes" in out


def test_cli_selection_errors(dataset, cli):
    code, _, err = cli("inpaint", dataset, "--subjects", "S9")
    assert code == 2 and "S9" in err
    code, _, err = cli("inpaint", dataset, "--takes", "reference")
    assert code == 2 and "not tattooed" in err
    code, _, err = cli("inpaint", dataset, "--takes", "nope")
    assert code == 2 and "nope" in err


def test_missing_reference_capture_is_one_line_error(dataset, cli):
    (dataset / "S1" / "reference.usdc").unlink()
    code, out, err = cli("inpaint", dataset)
    assert code == 2
    assert err.startswith("liplab: error: subject S1 has no reference capture") and err.count("\n") == 1
    assert not (dataset / "S1" / "frames_inpainted").exists()


def test_frame_of_the_wrong_size_is_a_clear_error_and_changes_nothing(dataset, cli):
    from liplab.dataset import Dataset
    from liplab.dataset.images import read_image, write_image

    take = Dataset.open(dataset).subject("S1").take("train_02_pucker")
    path = take.assets("mono", "frame")[7]
    write_image(path, read_image(path)[:, :300])
    code, out, err = cli("inpaint", dataset, "--takes", "train_02_pucker")
    assert code == 2
    assert "train_02_pucker frame 7" in err and "300x240" in err and "320x240" in err
    take = Dataset.open(dataset).subject("S1").take("train_02_pucker")
    assert "frameInpainted" not in take.asset_kinds("mono")
    assert not (dataset / "S1" / "frames_inpainted").exists()  # not even the folders made for the frames


def test_report_needs_inpainted_takes(dataset):
    from liplab.inpaint import report

    with pytest.raises(InputError, match="run `liplab inpaint"):
        report(dataset)
