"""Concurrent writers of one take (issue #14.1): never a lost update.

Each pair starts ``liplab convert images ... --add --overwrite`` (new frames) and ``liplab convert npz
... --add --overwrite`` (a new GroundTruth) into the same take, the second up to 1.5 s after the first
(order and delay drawn from a seeded generator), as two real processes. Afterwards the take must hold
both updates (the writers were serialized by the take's writer lock), or exactly one of them with the
other writer having failed with a clear one-line message: a run where both exit 0 but one update is
missing is a lost update.

Runs standalone too, against any checkout's code (e.g. ``PYTHONPATH=/path/to/other/checkout python
tests/test_take_lock.py 25``), which is how the lost updates of the unlocked code are reproduced.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

F = 240  # frames: enough images that the import lasts a while, so the writers overlap


def _default_signals():
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _liplab(*argv, cwd):
    env = dict(os.environ, LIPLAB_PROGRESS="0")
    return subprocess.Popen([sys.executable, "-m", "liplab", *map(str, argv)], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_default_signals)


def _grid():
    y, x = np.mgrid[0:3, 0:4].astype(np.float32)
    pts = np.stack([x.ravel(), y.ravel(), np.zeros(12, np.float32)], axis=1)
    faces = []
    for r in range(2):
        for c in range(3):
            a, b, d, e = r * 4 + c, r * 4 + c + 1, (r + 1) * 4 + c, (r + 1) * 4 + c + 1
            faces += [[a, b, e], [a, e, d]]
    return pts, np.array(faces)


def _inputs(folder: Path, k: int):
    """Pair k's NPZ (GroundTruth moved by k mm) and frames (noise of seed k)."""
    from liplab.dataset.images import write_image

    pts, faces = _grid()
    npz = folder / f"gt{k}.npz"
    np.savez(npz, points=np.broadcast_to(pts + 0.1 * k, (F, 12, 3)).astype(np.float32), faces=faces)
    frames = folder / f"frames{k}"
    frames.mkdir()
    rng = np.random.default_rng(k)
    for i in range(F):
        write_image(frames / f"{i:04d}.png", rng.integers(0, 256, (48, 64, 3), dtype=np.uint8))
    return npz, frames


def make_dataset(folder: Path) -> Path:
    npz, frames = _inputs(folder, 0)
    ds = folder / "ds"
    cams = folder / "cams.json"
    cams.write_text(json.dumps({"mono": {"K": [[60, 0, 32], [0, 60, 24], [0, 0, 1]], "R": np.eye(3).tolist(),
                                         "t": [0, 0, 60], "width": 64, "height": 48}}))
    common = ["--dataset", ds, "--subject", "S1", "--take", "T1"]
    for argv in (["convert", "npz", npz, *common], ["convert", "images", frames, "--camera", "mono", "--add", *common],
                 ["convert", "cameras", cams, "--add", *common]):
        p = _liplab(*argv, cwd=folder)
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    return ds


def run_pairs(folder: Path, pairs: int, seed: int) -> dict:
    """Run ``pairs`` concurrent write pairs; return counts of outcomes (and the failures' messages)."""
    from liplab.dataset import Dataset

    ds = make_dataset(folder)
    rng = np.random.default_rng(seed)
    counts = {"both": 0, "one_refused": 0, "lost": 0, "bad": 0, "messages": []}
    for k in range(1, pairs + 1):
        npz, frames = _inputs(folder, k)
        common = ["--dataset", ds, "--subject", "S1", "--take", "T1", "--add", "--overwrite"]
        cmds = {"images": ["convert", "images", frames, "--camera", "mono", *common],
                "npz": ["convert", "npz", npz, "--as", "GroundTruth", *common]}
        order = ["images", "npz"] if rng.random() < 0.75 else ["npz", "images"]  # mostly: the slow one first
        procs = {order[0]: _liplab(*cmds[order[0]], cwd=folder)}
        time.sleep(float(rng.uniform(0.0, 1.5)))
        procs[order[1]] = _liplab(*cmds[order[1]], cwd=folder)
        res = {n: (p.wait(timeout=600), *p.communicate()) for n, p in procs.items()}
        take = Dataset.open(ds).subject("S1").take("T1")
        gt_new = np.array_equal(take.read_mesh("GroundTruth", 0, 1)[0], _grid()[0] + np.float32(0.1 * k))
        files = take.assets("mono", "frame")
        frames_new = len(files) == F and all(
            files[i].read_bytes() == (frames / f"{i:04d}.png").read_bytes() for i in (0, F // 2, F - 1))
        landed = {"npz": gt_new, "images": frames_new}
        codes = {n: r[0] for n, r in res.items()}
        errs = {n: r[2] for n, r in res.items()}
        if any("Traceback" in e or "internal error" in e for e in errs.values()) or \
                any(c not in (0, 2) for c in codes.values()):
            counts["bad"] += 1
            counts["messages"].append(f"pair {k}: {codes} {errs}")
        elif all(c == 0 for c in codes.values()):
            if all(landed.values()):
                counts["both"] += 1
            else:
                counts["lost"] += 1
                counts["messages"].append(f"pair {k}: both exited 0 but {[n for n, v in landed.items() if not v]} "
                                          f"did not land")
        else:  # one refused: it must have said so in one line, and the other's update must be there
            refused = [n for n, c in codes.items() if c == 2]
            ok = [n for n, c in codes.items() if c == 0]
            clear = all(len(errs[n].strip().splitlines()) == 1 for n in refused)
            if len(ok) == 1 and landed[ok[0]] and not landed[refused[0]] and clear:
                counts["one_refused"] += 1
                counts["messages"].append(f"pair {k}: {refused[0]} refused: {errs[refused[0]].strip()}")
            else:
                counts["lost" if not all(landed[n] for n in ok) else "bad"] += 1
                counts["messages"].append(f"pair {k}: {codes} landed {landed} {errs}")
    return counts


def _check(counts: dict, pairs: int, folder: Path) -> None:
    print(f"{pairs} concurrent write pairs: {counts['both']} both landed, {counts['one_refused']} one refused "
          f"clearly, {counts['lost']} lost updates")
    assert counts["lost"] == 0 and counts["bad"] == 0, counts["messages"]
    assert counts["both"] + counts["one_refused"] == pairs
    # the writers were serialized, so both landing is the rule; the dataset is clean afterwards
    assert counts["both"] >= pairs // 2, counts
    p = _liplab("validate", folder / "ds", "--strict", "--no-usd-validators", cwd=folder)
    out, err = p.communicate(timeout=300)
    assert p.returncode == 0, out + err


def test_concurrent_writers_of_one_take(tmp_path):
    pairs = 3
    counts = run_pairs(tmp_path, pairs, seed=14)
    _check(counts, pairs, tmp_path)


@pytest.mark.slow
def test_concurrent_writers_of_one_take_many(tmp_path):
    pairs = 50
    counts = run_pairs(tmp_path, pairs, seed=1414)
    _check(counts, pairs, tmp_path)


if __name__ == "__main__":  # python tests/test_take_lock.py [pairs] [seed]: the counts, for any checkout
    import tempfile

    n = int(sys.argv[1]) if len(sys.argv) > 1 else 25
    with tempfile.TemporaryDirectory() as d:
        c = run_pairs(Path(d), n, int(sys.argv[2]) if len(sys.argv) > 2 else 1)
    print({k: v for k, v in c.items() if k != "messages"})
    for m in c["messages"]:
        print(m[:300])
