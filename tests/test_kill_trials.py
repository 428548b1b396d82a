"""Kill trials (issue #14): SIGKILL at random, seeded moments of convert, export, train and correct.

Each trial runs one real ``liplab`` process that replaces a result (``--overwrite``), kills it at a
moment drawn uniformly from the later part of its measured run time (the start is only imports), and
then checks:

* every file of the result is the old or the new *complete* version: the take (its bytes unchanged, or
  it opens and holds the complete new data), the frames it references (all present, byte-equal to the
  old or the new source), the export and the plate and clip folders it references, the model file;
* ``liplab validate`` finds no error; debris of the killed writer is at most reported as warnings, and
  after ``liplab validate --fix`` there is none (``--strict`` passes).

A trial whose process finished before the kill is not counted; the test needs at least 20 real kills.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow

F_BIG, V_SIDE = 1200, 40         # convert trials: a 1,200-frame take of a 40 x 40 grid (1,600 vertices)
F_IMG, IMG = 400, (64, 48)       # frames of the export trials (the convert trials' images: F_BIG)
TRIALS = {"convert npz": 5, "convert images": 5, "export": 6, "train": 4, "correct": 4}


def _default_signals():
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _env():
    return dict(os.environ, LIPLAB_PROGRESS="0")


def liplab(*argv, cwd, check=True):
    r = subprocess.run([sys.executable, "-m", "liplab", *map(str, argv)], cwd=cwd, env=_env(),
                       capture_output=True, text=True, timeout=900)
    if check:
        assert r.returncode == 0, (argv, r.stdout[-2000:], r.stderr[-2000:])
    return r


def timed(*argv, cwd, runs: int = 3) -> float:
    """Median wall time of ``runs`` uninterrupted runs (the first is cold)."""
    times = []
    for _ in range(runs):
        t0 = time.monotonic()
        liplab(*argv, cwd=cwd)
        times.append(time.monotonic() - t0)
    return float(np.median(times))


def moment(rng, dur: float) -> float:
    """A kill moment: uniform over the run, past the first quarter (imports only), a little beyond its
    usual end (so that kills land on the last renames too; a run that finished first does not count)."""
    return float(rng.uniform(0.25, 1.05)) * dur


def killed_run(argv, cwd, at: float) -> bool:
    """Run ``liplab argv``, SIGKILL it ``at`` seconds after the start; True when the kill landed."""
    p = subprocess.Popen([sys.executable, "-m", "liplab", *map(str, argv)], cwd=cwd, env=_env(),
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, preexec_fn=_default_signals)
    try:
        p.wait(timeout=at)
    except subprocess.TimeoutExpired:
        p.send_signal(signal.SIGKILL)
    _, err = p.communicate(timeout=120)
    if p.returncode == -signal.SIGKILL:
        return True
    assert p.returncode == 0, err  # finished before the kill: it must have succeeded
    return False


def validate_then_fix(path: Path, cwd: Path) -> list[str]:
    """validate (no errors allowed), validate --fix, validate --strict (nothing left); the warnings first seen."""
    r = liplab("validate", path, "--no-usd-validators", cwd=cwd, check=False)
    assert r.returncode == 0, r.stdout + r.stderr  # debris is reported as warnings, never an error
    warnings = [ln for ln in r.stdout.splitlines() if ln.startswith("warning:")]
    liplab("validate", path, "--no-usd-validators", "--fix", cwd=cwd, check=False)
    r = liplab("validate", path, "--no-usd-validators", "--strict", cwd=cwd, check=False)
    assert r.returncode == 0, r.stdout + r.stderr
    return warnings


# ---------------------------------------------------------------------- inputs
def grid(n: int = V_SIDE):
    y, x = np.mgrid[0:n, 0:n].astype(np.float32)
    pts = np.stack([x.ravel(), y.ravel(), np.zeros(n * n, np.float32)], axis=1)
    faces = []
    for r in range(n - 1):
        for c in range(n - 1):
            a, b, d, e = r * n + c, r * n + c + 1, (r + 1) * n + c, (r + 1) * n + c + 1
            faces += [[a, b, e], [a, e, d]]
    return pts, np.array(faces, np.int32)


def npz_version(folder: Path, k: int, frames: int = F_BIG) -> Path:
    pts, faces = grid()
    path = folder / f"gt{k}.npz"
    if not path.exists():
        rng = np.random.default_rng(k)
        np.savez(path, points=(pts[None] + rng.normal(0, 0.01, (frames, len(pts), 3))).astype(np.float32),
                 faces=faces)
    return path


def frames_version(folder: Path, k: int, n: int = F_IMG) -> Path:
    from liplab.dataset.images import write_image

    out = folder / f"frames{k}-{n}"
    if not out.exists():
        out.mkdir()
        rng = np.random.default_rng(1000 + k)
        for i in range(n):
            write_image(out / f"{i:04d}.png", rng.integers(0, 256, (IMG[1], IMG[0], 3), dtype=np.uint8))
    return out


def cameras_file(folder: Path) -> Path:
    path = folder / "cams.json"
    path.write_text(json.dumps({"mono": {"K": [[60, 0, 32], [0, 60, 24], [0, 0, 1]], "R": np.eye(3).tolist(),
                                         "t": [0, 0, 80], "width": IMG[0], "height": IMG[1]}}))
    return path


def take_state(ds: Path, take: str = "T1") -> dict:
    """What a check needs of a take: its bytes, GroundTruth frame 0/last, and its frames' bytes."""
    from liplab.dataset import Dataset

    t = Dataset.open(ds).subject("S1").take(take)
    state = {"bytes": t.path.read_bytes()}
    if "GroundTruth" in t.meshes():
        state["gt"] = t.read_mesh("GroundTruth")
    if "mono" in t.cameras() and "frame" in t.asset_kinds("mono"):
        state["frames"] = [p.read_bytes() for p in t.assets("mono", "frame")]
    return state


def plate_frames(src: Path) -> list[bytes]:
    return [p.read_bytes() for p in sorted(src.iterdir())]


# ---------------------------------------------------------------------- export helpers
def export_refs(out: Path) -> tuple[Path, Path, list[Path]]:
    """(plate folder, clip folder, clip layers) the export file references."""
    from pxr import Sdf

    layer = Sdf.Layer.OpenAsAnonymous(str(out))
    tex = layer.GetAttributeAtPath("/Take/Plate/Looks/PlateMaterial/Frame.inputs:file")
    plate = (out.parent / tex.default.path).parent
    clips = layer.GetPrimAtPath("/Take/Geometry").GetInfo("clips")["default"]
    paths = [out.parent / a.path for a in clips["assetPaths"]]
    return plate, paths[0].parent, paths


def check_export(out: Path, versions: dict, frames_sources: dict) -> str:
    """The export in place is complete and consistent: which frames version its plate holds."""
    from pxr import Usd

    plate, clip_dir, clips = export_refs(out)
    got = [p.read_bytes() for p in sorted(plate.iterdir())]
    match = [k for k, src in frames_sources.items() if got == versions.setdefault(k, plate_frames(src))]
    assert match, f"{out} references {plate.name}, which holds no complete version of the frames"
    assert all(c.is_file() for c in clips) and (clip_dir / "manifest.usda").is_file()
    stage = Usd.Stage.Open(str(out))
    pts = stage.GetAttributeAtPath("/Take/Geometry/GroundTruth.points").Get(stage.GetEndTimeCode())
    assert pts is not None and len(pts) == V_SIDE * V_SIDE  # the clips resolve to the last frame
    return match[0]


# ---------------------------------------------------------------------- the trials
@pytest.fixture(scope="module")
def world(tmp_path_factory, quick_dataset):
    base = tmp_path_factory.mktemp("kill")
    src = base / "src"
    src.mkdir()
    # convert trials: one big take
    d1 = base / "convert"
    liplab("convert", "npz", npz_version(src, 0), "--dataset", d1 / "ds", "--subject", "S1", "--take", "T1",
           cwd=base)
    liplab("convert", "cameras", cameras_file(src), "--add", "--dataset", d1 / "ds", "--subject", "S1", "--take",
           "T1", cwd=base)
    # export trials: a take with cameras and frames, F_IMG frames
    d2 = base / "export"
    common = ["--dataset", d2 / "ds", "--subject", "S1", "--take", "T1"]
    liplab("convert", "npz", npz_version(src, 100, F_IMG), *common, cwd=base)
    liplab("convert", "cameras", cameras_file(src), "--add", *common, cwd=base)
    liplab("convert", "images", frames_version(src, 0), "--camera", "mono", "--add", *common, cwd=base)
    (d2 / "out").mkdir()
    # train / correct trials: the quick dataset, tracked, registered, with oracle contour maps
    from test_correction import oracle_maps

    d3 = base / "tracked"
    shutil.copytree(quick_dataset, d3 / "ds")
    liplab("track", d3 / "ds", cwd=base)
    liplab("correspond", d3 / "ds", cwd=base)
    oracle_maps(d3 / "ds")
    return {"base": base, "src": src, "convert": d1, "export": d2, "tracked": d3}


def test_kill_trials(world):
    rng = np.random.default_rng(20161214)
    src = world["src"]
    kills, trials, log = 0, 0, []

    # --- convert npz / convert images into one take
    d1 = world["convert"]
    ds1 = d1 / "ds"
    common = ["--dataset", ds1, "--subject", "S1", "--take", "T1", "--add", "--overwrite"]
    liplab("convert", "images", frames_version(src, 0, F_BIG), "--camera", "mono", *common, cwd=d1)
    t_npz = timed("convert", "npz", npz_version(src, 1), "--as", "GroundTruth", *common, cwd=d1)
    t_img = timed("convert", "images", frames_version(src, 1, F_BIG), "--camera", "mono", *common, cwd=d1)
    k = 1
    for op, n, dur in (("convert npz", TRIALS["convert npz"], t_npz), ("convert images", TRIALS["convert images"], t_img)):
        landed = 0
        for attempt in range(6 * n):
            if landed >= n:
                break
            k += 1
            old = take_state(ds1)
            if op == "convert npz":
                argv, new_src = ["convert", "npz", npz_version(src, k), "--as", "GroundTruth", *common], npz_version(src, k)
            else:
                new_src = frames_version(src, k, F_BIG)
                argv = ["convert", "images", new_src, "--camera", "mono", *common]
            at = moment(rng, dur)
            trials += 1
            hit = killed_run(argv, d1, at)
            landed += hit
            kills += hit
            now = take_state(ds1)
            if now["bytes"] == old["bytes"]:
                outcome = "old"
                assert now.get("frames") == old.get("frames")  # the old take's frames are intact
            else:
                outcome = "new"
                if op == "convert npz":
                    with np.load(new_src) as z:
                        assert np.array_equal(now["gt"], z["points"])
                    assert now.get("frames") == old.get("frames")
                else:
                    assert now["frames"] == plate_frames(new_src)
                    assert np.array_equal(now["gt"], old["gt"])
            warnings = validate_then_fix(ds1 / "S1", d1)
            log.append(f"{op} at {at:.2f}s: {'killed' if hit else 'finished'}, {outcome}, {len(warnings)} warning(s)")

    # --- export with plate and clips, replacing the previous export
    d2 = world["export"]
    ds2, out = d2 / "ds", d2 / "out" / "take.usdc"
    ecommon = ["--dataset", ds2, "--subject", "S1", "--take", "T1", "--add", "--overwrite"]
    export = ["export", ds2 / "S1" / "T1", "--out", out, "--plate", "--clips", "50", "--overwrite"]
    t_exp = timed(*export, cwd=d2)
    versions, sources = {}, {0: frames_version(src, 0)}
    check_export(out, versions, sources)
    landed = 0
    for attempt in range(6 * TRIALS["export"]):
        if landed >= TRIALS["export"]:
            break
        k += 1
        sources[k] = frames_version(src, k)
        liplab("convert", "images", sources[k], "--camera", "mono", *ecommon, cwd=d2)  # new frames to export
        before = out.read_bytes()
        before_version = check_export(out, versions, sources)
        at = moment(rng, t_exp)
        trials += 1
        hit = killed_run(export, d2, at)
        landed += hit
        kills += hit
        version = check_export(out, versions, sources)  # complete, whatever was killed
        if out.read_bytes() == before:
            assert version == before_version
            outcome = "old"
        else:
            assert version == k
            outcome = "new"
        warnings = validate_then_fix(out, d2)
        # nothing but the export and the folders it references is left beside it
        plate, clip_dir, _ = export_refs(out)
        assert sorted(p.name for p in out.parent.iterdir()) == sorted([out.name, plate.name, clip_dir.name])
        log.append(f"export at {at:.2f}s: {'killed' if hit else 'finished'}, {outcome}, {len(warnings)} warning(s)")

    # --- train (model file) and correct (a take), on the tracked quick dataset
    d3 = world["tracked"]
    ds3, model = d3 / "ds", d3 / "m.npz"
    train = ["train", ds3, "--subjects", "S1,S4", "--out", model, "--overwrite"]
    t_train = timed(*train, cwd=d3)
    from liplab.modelio import load_model

    ref_arrays, _ = load_model(model)
    correct = ["correct", ds3 / "S5" / "test_01", "--model", model, "--name", "kt", "--overwrite"]
    t_corr = timed(*correct, cwd=d3)
    from liplab.dataset import Dataset

    ref_pts = Dataset.open(ds3).subject("S5").take("test_01").read_mesh("Corrected/kt")
    for op, argv, dur, n in (("train", train, t_train, TRIALS["train"]), ("correct", correct, t_corr, TRIALS["correct"])):
        landed = 0
        for attempt in range(6 * n):
            if landed >= n:
                break
            target = model if op == "train" else ds3 / "S5" / "test_01.usdc"
            old = target.read_bytes()
            at = moment(rng, dur)
            trials += 1
            hit = killed_run(argv, d3, at)
            landed += hit
            kills += hit
            now = target.read_bytes()
            # every run computes the same result (liplab is deterministic): "new" equals the reference run's
            if op == "train":
                arrays, _ = load_model(model)  # complete: it loads, and holds the reference arrays
                assert arrays.keys() == ref_arrays.keys()
                assert all(np.array_equal(arrays[a], ref_arrays[a]) for a in arrays)
            else:
                if now != old:
                    pts = Dataset.open(ds3).subject("S5").take("test_01").read_mesh("Corrected/kt")
                    assert np.array_equal(pts, ref_pts)
            outcome = "old" if now == old else "new"
            warnings = validate_then_fix(ds3 / ("S1" if op == "train" else "S5"), d3)
            log.append(f"{op} at {at:.2f}s: {'killed' if hit else 'finished'}, {outcome}, {len(warnings)} warning(s)")
    print("\n".join(log))
    print(f"{kills} SIGKILLs in {trials} trials, 0 inconsistent results")
    assert kills >= 20, log
