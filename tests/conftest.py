"""Shared pytest fixtures."""

from __future__ import annotations

import os

import pytest
from hypothesis import HealthCheck, settings

# CI may run on a busy machine: property tests get no per-example deadline and no too-slow health check
# (both measure wall time), and draw their examples from a fixed seed, so a run is the same on any machine.
settings.register_profile("liplab", deadline=None, derandomize=True,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("liplab")

os.environ.setdefault("LIPLAB_PROGRESS", "0")


@pytest.fixture
def cli(capsys):
    """Run the `liplab` CLI in-process as a user would; return (exit code, stdout, stderr)."""
    from liplab.cli import main

    def _run(*argv: str):
        try:
            code = main([str(a) for a in argv])
        except SystemExit as exc:  # argparse errors / --help
            code = exc.code if isinstance(exc.code, int) else 2
        out, err = capsys.readouterr()
        return code, out, err

    return _run


def _synth_key() -> str:
    """Content hash of the synthetic world's code and recipe: a cached test dataset is reused only
    while neither changed."""
    import hashlib
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for p in sorted((root / "liplab" / "synth").glob("*.py")) + sorted((root / "liplab" / "dataset").glob("*.py")) \
            + [root / "datasets" / "default.toml"]:
        h.update(p.read_bytes())
    return h.hexdigest()[:12]


def ensure_quick(subjects: str = "S1,S4,S5"):
    """Path of a quick-profile dataset of ``subjects`` generated once per code version (cached in the
    system temp folder, keyed by a hash of liplab/synth, liplab/dataset and the recipe)."""
    import fcntl
    import shutil
    import tempfile
    from pathlib import Path

    from liplab.synth.generate import generate

    base = Path(tempfile.gettempdir()) / "liplab-test-data"
    base.mkdir(exist_ok=True)
    out = base / f"quick-{subjects.replace(',', '')}-{_synth_key()}"
    with open(base / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        # datasets of older code versions are dead weight (1.3 GB after a dozen): the two newest stay (another
        # checkout of a nearby version may be reading one), older ones go
        others = sorted((p for p in base.glob("quick-*") if p != out), key=lambda p: p.stat().st_mtime)
        for old in others[:-2]:
            shutil.rmtree(old, ignore_errors=True)
        if not (out / "dataset.usda").exists():
            recipe = Path(__file__).resolve().parents[1] / "datasets" / "default.toml"
            generate(recipe, out, profile="quick", subjects=subjects.split(","), overwrite=True)
    return out


@pytest.fixture(scope="session")
def quick_dataset():
    """A generated quick dataset (S1, S4, S5); read-only: copy it before writing."""
    return ensure_quick()


def oracle_maps(root) -> None:
    """Write EXR contour maps for every take: true polylines drawn with a 1.2 px Gaussian profile."""
    import json

    import cv2
    import numpy as np

    from liplab.dataset import Dataset
    from liplab.dataset.exr import write_exr

    ds = Dataset.open(root)
    for s in ds.subjects():
        sub = ds.subject(s)
        for t in sub.takes():
            tk = sub.take(t)
            doc = json.loads((sub.dir / "labels" / f"{t}.json").read_text())
            W, H = doc["image_size"]
            paths = []
            out_dir = tk.default_asset_dir("mono", "contours")
            out_dir.mkdir(parents=True, exist_ok=True)
            for f in range(tk.num_frames):
                ch = {}
                for kind in ("inner", "outer"):
                    img = np.zeros((H * 4, W * 4), np.uint8)
                    for line in doc["frames"][str(f)][kind]:
                        pts = np.round((np.asarray(line) - 0.5) * 4 + 1.5).astype(np.int32)
                        cv2.polylines(img, [pts], False, 255, 1)
                    m = cv2.resize(img.astype(np.float32) / 255, (W, H), interpolation=cv2.INTER_AREA)
                    m = cv2.GaussianBlur(m, (0, 0), 1.2)
                    ch[kind] = (m / max(m.max(), 1e-6)).astype(np.float32)
                p = out_dir / f"{f:05d}.exr"
                write_exr(p, ch, {"camera": "mono", "frame": f, "detector": "oracle"})
                paths.append(p)
            tk.write_assets("mono", "contours", paths)
            tk.save()


@pytest.fixture(scope="session")
def tracked(quick_dataset, tmp_path_factory):
    """Quick dataset copy (S1, S4 train; S5 never trained): tracked, registered, with *oracle* contour
    maps rasterized from the true contour polylines (the correction tested apart from the detector)."""
    import shutil

    from liplab.cli import main

    root = tmp_path_factory.mktemp("pipeline") / "ds"
    shutil.copytree(quick_dataset, root)
    assert main(["track", str(root)]) == 0
    assert main(["correspond", str(root)]) == 0
    oracle_maps(root)
    return root
