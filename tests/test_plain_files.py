"""The plain-files round trip (issue 16 item 5): `liplab synth ... --export-files DIR` writes the world as
plain files only, the README's script ("Your own capture", "The plain-files round trip") builds a dataset
from them with `liplab convert` alone, and `liplab reproduce` on it gives the native dataset's Table 1.

Slow: the README block runs as written on the quick profile (generation, export, import, two main jobs).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
HEADING = "**The plain-files round trip.**"
TOLERANCE_CM = 1e-6


def plain_files_block() -> str:
    """The shell block of the README's plain-files round trip, as written."""
    text = (ROOT / "README.md").read_text()
    part = text[text.index(HEADING):]
    return re.search(r"```\n(.*?)```", part, re.S).group(1)


def _env() -> dict:
    return {**os.environ, "LIPLAB_PROGRESS": "0", "PYTHONPATH": str(ROOT),
            "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}


def run_block(block: str, cwd: Path, timeout: int = 3600) -> subprocess.CompletedProcess:
    res = subprocess.run(["bash", "-e", "-o", "pipefail", "-c", block], cwd=cwd, env=_env(), capture_output=True,
                         text=True, timeout=timeout)
    assert res.returncode == 0, f"the README block failed ({res.returncode}): {res.stderr[-1500:]}"
    return res


def compare_datasets(native, plain, subjects=None) -> list[str]:
    """What differs between two datasets in what the main job reads (empty: nothing). Meshes, frames,
    landmarks, categories, tattoo marks, the manifest and the reference captures must be bitwise equal;
    cameras and the tracker model (in cm) equal to 1e-12."""
    from liplab.dataset import Dataset
    from liplab.face_model import FaceModel

    a, b = Dataset.open(native), Dataset.open(plain)
    out = []
    if subjects is None and a.manifest() != b.manifest():
        out.append("manifest differs")
    ma, mb = FaceModel.load(a.root / "tracker" / "model.npz"), FaceModel.load(b.root / "tracker" / "model.npz")
    for k in ("neutral", "identity_basis", "blendshapes", "landmark_bary", "contour_field"):
        # shapes compared in cm: the synthetic tracker's model is stored in mm, an imported one in cm
        sa, sb = (ma.unit_scale, mb.unit_scale) if k in ("neutral", "identity_basis", "blendshapes") else (1, 1)
        d = float(np.abs(np.asarray(getattr(ma, k), float) * sa - np.asarray(getattr(mb, k), float) * sb).max())
        if d > 1e-12:
            out.append(f"tracker model {k} differs by {d:.3g}")
    for k in ("faces", "landmark_tri", "lip_vertices", "mouth_vertices"):
        if not np.array_equal(getattr(ma, k), getattr(mb, k)):
            out.append(f"tracker model {k} differs")
    if ma.contour_level != mb.contour_level:
        out.append("tracker model contour level differs")
    if subjects is None and a.subjects() != b.subjects():
        return out + [f"subjects {a.subjects()} != {b.subjects()}"]
    for s in subjects or a.subjects():
        sa, sb = a.subject(s), b.subject(s)
        ra, rb = sa.read_reference(), sb.read_reference()
        for k in ("points", "faces", "uv", "mouth_mask", "lip_vertices", "landmarks"):
            x, y = ra.get(k), rb.get(k)
            if (x is None) != (y is None) or (x is not None and not np.array_equal(np.asarray(x), np.asarray(y))):
                out.append(f"{s} reference {k} differs")
        if sorted(sa.takes()) != sorted(sb.takes()):
            out.append(f"{s}: takes differ")
            continue
        for t in sa.takes():
            ta, tb = sa.take(t), sb.take(t)
            where = f"{s}/{t}"
            if (ta.fps, ta.start, ta.num_frames) != (tb.fps, tb.start, tb.num_frames):
                out.append(f"{where}: fps/start/frames differ")
            if ta.categories() != tb.categories():
                out.append(f"{where}: categories differ")
            for attr in ("tattooed",):
                def get(tk):
                    try:
                        return bool(tk.read_attribute("", attr))
                    except Exception:  # noqa: BLE001
                        return False
                if get(ta) != get(tb):
                    out.append(f"{where}: {attr} differs")
            if not np.array_equal(ta.read_mesh("GroundTruth"), tb.read_mesh("GroundTruth")) \
                    or not np.array_equal(ta.read_faces("GroundTruth"), tb.read_faces("GroundTruth")):
                out.append(f"{where}: GroundTruth differs")
            ua, ub = ta.read_uv("GroundTruth"), tb.read_uv("GroundTruth")
            if (ua is None) != (ub is None) or (ua is not None and not np.array_equal(ua, ub)):
                out.append(f"{where}: GroundTruth uv differs")
            for c in tb.cameras():
                if c not in ta.cameras():
                    out.append(f"{where}: extra camera {c}")
                    continue
                if ta.has_calibration(c) != tb.has_calibration(c):
                    out.append(f"{where}: camera {c} calibration presence differs")
                elif tb.has_calibration(c):
                    ca, cb = ta.read_camera(c), tb.read_camera(c)
                    for k in ("K", "R", "t", "dist"):
                        d = float(np.abs(np.asarray(getattr(ca, k)) - np.asarray(getattr(cb, k))).max())
                        if d > 1e-12:
                            out.append(f"{where}: camera {c} {k} differs by {d:.3g}")
                if "frame" in ta.asset_kinds(c):
                    fa, fb = ta.assets(c, "frame"), tb.assets(c, "frame")
                    if len(fa) != len(fb) or any(x.read_bytes() != y.read_bytes() for x, y in zip(fa, fb)):
                        out.append(f"{where}: camera {c} frames differ")
                pa, pb = f"Capture/Cameras/{c}", f"Capture/Cameras/{c}"
                la = "landmarks" in ta.frame_data(pa)
                if la != ("landmarks" in tb.frame_data(pb)):
                    out.append(f"{where}: camera {c} landmark presence differs")
                elif la and not np.array_equal(ta.read_frame_data(pa, "landmarks"), tb.read_frame_data(pb, "landmarks"),
                                               equal_nan=True):
                    out.append(f"{where}: camera {c} landmarks differ")
            for c in ta.cameras():
                if c not in tb.cameras() and ("frame" in ta.asset_kinds(c) or c == "mono"):
                    out.append(f"{where}: camera {c} with frames missing")
            la, lb = sa.dir / "labels" / f"{t}.json", sb.dir / "labels" / f"{t}.json"
            if la.is_file() != lb.is_file():
                out.append(f"{where}: labels presence differs")
            elif la.is_file():
                import json

                ja, jb = json.loads(la.read_text()), json.loads(lb.read_text())
                if ja["frames"] != jb["frames"]:
                    out.append(f"{where}: labels differ")
    ca, cb = a.root / "truth" / "correspondence.npz", b.root / "truth" / "correspondence.npz"
    if ca.is_file() != cb.is_file():
        out.append("truth/correspondence.npz presence differs")
    elif ca.is_file():
        with np.load(ca) as za, np.load(cb) as zb:
            if any(not np.array_equal(za[k], zb[k]) for k in ("tracker_tri_on_hq", "tracker_bary_on_hq")):
                out.append("truth/correspondence.npz differs")
    return out


def table1_differences(native_reports: Path, plain_reports: Path) -> dict:
    """Largest absolute differences (cm) of Table 1's per-frame errors and means."""
    import pandas as pd

    fa = pd.read_csv(native_reports / "table1_frames.csv")
    fb = pd.read_csv(plain_reports / "table1_frames.csv")
    keys = ["subject", "take", "frame", "method"]
    if not fa[["category", "tracked"]].equals(fb[["category", "tracked"]]):
        raise AssertionError("Table 1's frames have other categories or tracking status")
    m = fa.merge(fb, on=keys, suffixes=("_a", "_b"), how="outer", indicator=True)
    out = {"rows_native": len(fa), "rows_plain": len(fb), "unmatched": int((m["_merge"] != "both").sum())}
    for col in ("error_cm", "true_cm", "surface_cm", "registration_cm"):
        if f"{col}_a" in m:
            d = (m[f"{col}_a"] - m[f"{col}_b"]).abs()
            out[col] = float(d.max()) if len(d) else 0.0
    ta, tb = pd.read_csv(native_reports / "table1.csv"), pd.read_csv(plain_reports / "table1.csv")
    num = [c for c in ta.columns if c in tb.columns and pd.api.types.is_numeric_dtype(ta[c])]
    out["table1_csv"] = float(np.nanmax(np.abs(ta[num].to_numpy(float) - tb[num].to_numpy(float)))) if num else 0.0
    return out


def test_readme_block_is_plain_convert():
    """The block builds the dataset with `liplab convert` alone (besides the synth that makes the files,
    `info` and `reproduce`)."""
    block = plain_files_block()
    commands = re.findall(r"(?:^|;|do|then)\s*liplab (\w[\w-]*)", block, re.M)
    assert set(commands) == {"synth", "convert", "info", "reproduce"}, commands
    assert "--export-files plain" in block and "python" not in block


@pytest.fixture
def tiny(tmp_path, capsys):
    from bad_inputs.inputs import build_tiny
    from liplab.cli import main

    ds = build_tiny(lambda *a: (main([str(x) for x in a]), "", ""), tmp_path / "tiny")
    capsys.readouterr()
    return ds


def test_new_converters_on_the_tiny_take(cli, tiny, tmp_path):
    """categories, images --tattooed, a replaced Coarse mesh (imported: adopted), correspondence refusals."""
    from bad_inputs.inputs import grid_faces, grid_points, write_images
    from liplab.dataset import Dataset
    from liplab.tracking.adopt import is_imported

    common = ["--dataset", tiny, "--subject", "S1", "--take", "T1"]
    (tmp_path / "cats.txt").write_text("neutral\nrolling\nrolling\npucker\n")
    code, _, err = cli("convert", "categories", tmp_path / "cats.txt", *common)
    assert code == 0, err
    take = Dataset.open(tiny).subject("S1").take("T1")
    assert take.categories() == ["neutral", "rolling", "rolling", "pucker"]
    assert cli("convert", "categories", tmp_path / "cats.txt", *common)[0] == 2          # needs --overwrite
    write_images(tmp_path / "frames", seed=3)
    code, _, err = cli("convert", "images", tmp_path / "frames", *common, "--camera", "mono", "--add", "--overwrite",
                       "--tattooed")
    assert code == 0, err
    take = Dataset.open(tiny).subject("S1").take("T1")
    assert take.read_attribute("", "tattooed") is True or take.read_attribute("", "tattooed") == 1
    # a Coarse mesh replaced by another tracker's (no pose, no weights): the old pose goes with the old mesh
    assert not is_imported(take)
    np.savez(tmp_path / "other.npz", points=grid_points() * 1.02, faces=grid_faces())
    code, _, err = cli("convert", "npz", tmp_path / "other.npz", *common, "--as", "Coarse", "--add", "--overwrite")
    assert code == 0, err
    take = Dataset.open(tiny).subject("S1").take("T1")
    assert is_imported(take) and take.frame_data("Tracker/Coarse") == []
    # a correspondence needs the tracker model it embeds
    np.savez(tmp_path / "corr.npz", tracker_tri_on_hq=np.zeros(12, np.int64), tracker_bary_on_hq=np.full((12, 3), 1 / 3))
    code, _, err = cli("convert", "correspondence", tmp_path / "corr.npz", "--dataset", tiny)
    assert code == 2 and "has no tracker model yet" in err and not (tiny / "truth").exists()


@pytest.mark.slow
def test_plain_files_round_trip(tmp_path):
    (tmp_path / "datasets").mkdir()
    (tmp_path / "datasets" / "default.toml").write_text((ROOT / "datasets" / "default.toml").read_text())
    run_block(plain_files_block(), tmp_path)
    # the imported dataset holds what the native one holds (the job's inputs)
    assert compare_datasets(tmp_path / "datasets" / "quick", tmp_path / "mydata") == []
    # the native main job on the generated dataset, for comparison
    subprocess.run([sys.executable, "-m", "liplab", "reproduce", "--dataset", "datasets/quick", "--reports",
                    "reports/quick"], cwd=tmp_path, env=_env(), check=True, capture_output=True, timeout=3600)
    diff = table1_differences(tmp_path / "reports" / "quick", tmp_path / "mydata" / "reports")
    assert diff["unmatched"] == 0 and diff["rows_native"] == diff["rows_plain"], diff
    assert all(diff[k] <= TOLERANCE_CM for k in ("error_cm", "true_cm", "surface_cm", "registration_cm")), diff
    assert diff["table1_csv"] <= TOLERANCE_CM, diff
