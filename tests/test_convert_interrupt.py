"""Ctrl-C / kill during a conversion: the previous take stays intact, nothing half-written under its name.

Each test runs the real CLI in a subprocess and signals it at a known point: while it reads its input
(SIGINT, SIGTERM), or while the new take file is being written (SIGTERM, SIGKILL).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from liplab.dataset import Dataset
from liplab.dataset.meshio import write_obj


def _default_signals():
    # a user's Ctrl-C: when the test itself runs as a background job, SIGINT arrives ignored (SIG_IGN)
    # and Python would not install its KeyboardInterrupt handler in the child
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _start(args, tmp_path):
    env = dict(os.environ, LIPLAB_PROGRESS="1", PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "liplab", *map(str, args)], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, preexec_fn=_default_signals)


def _old_take(tmp_path):
    ds = Dataset.create(tmp_path / "ds")
    take = ds.add_subject("S1").create_take("T1", fps=30)
    pts = np.random.default_rng(0).standard_normal((3, 8, 3)).astype(np.float32)
    take.write_mesh("GroundTruth", pts, [[0, 1, 2], [2, 3, 4]])
    take.save()
    return take.path, take.path.read_bytes(), pts


def _wait_for(pred, proc, timeout=60.0):
    t0 = time.monotonic()
    while not pred():
        if proc.poll() is not None:
            out, err = proc.communicate()
            pytest.fail(f"conversion ended (code {proc.returncode}) before it could be interrupted: {err[-500:]!r}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            pytest.fail("timed out waiting for the conversion")
        time.sleep(0.001)


def _assert_intact(path, before, pts):
    assert path.read_bytes() == before
    take = Dataset.open(path.parent.parent).subject("S1").take("T1")
    assert np.array_equal(take.read_mesh("GroundTruth"), pts)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_while_reading_meshes(tmp_path, sig):
    path, before, pts = _old_take(tmp_path)
    folder = tmp_path / "objs"
    folder.mkdir()
    V = 3000
    rng = np.random.default_rng(1)
    write_obj(folder / "f00000.obj", rng.standard_normal((V, 3)), rng.integers(0, V, (2 * V, 3)))
    for i in range(1, 1500):  # many frames: the read phase lasts seconds
        shutil.copyfile(folder / "f00000.obj", folder / f"f{i:05d}.obj")
    proc = _start(["convert", "meshes", folder, "--dataset", "ds", "--subject", "S1", "--take", "T1",
                   "--overwrite"], tmp_path)
    # tqdm's bar on stderr means the conversion is reading meshes
    buf = b""
    os.set_blocking(proc.stderr.fileno(), False)

    def reading():
        nonlocal buf
        try:
            buf += proc.stderr.read() or b""
        except BlockingIOError:
            pass
        return b"read meshes" in buf

    _wait_for(reading, proc)
    time.sleep(0.2)
    proc.send_signal(sig)
    proc.wait(timeout=30)
    os.set_blocking(proc.stderr.fileno(), True)
    err = (buf + proc.stderr.read()).decode(errors="replace")
    assert proc.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err
    _assert_intact(path, before, pts)
    assert sorted(p.name for p in path.parent.iterdir()) == ["T1.usdc", "subject.usda"]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_signal_while_writing_take(tmp_path, sig):
    path, before, pts = _old_take(tmp_path)
    F, V = 1200, 10000  # ~140 MB take: writing it takes a noticeable fraction of a second
    # (random points: points on one line would make every triangle degenerate, which convert refuses)
    big = np.broadcast_to(np.random.default_rng(2).standard_normal((1, V, 3)).astype(np.float32), (F, V, 3))
    np.savez(tmp_path / "big.npz", points=big, faces=np.arange(3 * (V // 3)).reshape(-1, 3))
    proc = _start(["convert", "npz", tmp_path / "big.npz", "--dataset", "ds", "--subject", "S1", "--take",
                   "T1", "--overwrite"], tmp_path)
    folder = path.parent

    def writing():
        return any(p.name.startswith(".T1.") and ".tmp" in p.name for p in folder.iterdir())

    _wait_for(writing, proc)
    proc.send_signal(sig)
    proc.wait(timeout=30)
    leftovers = [p for p in folder.iterdir() if p.name.startswith(".")]
    if path.read_bytes() != before:
        # the signal landed after the atomic rename: the new take must then be complete
        take = Dataset.open(folder.parent).subject("S1").take("T1")
        assert take.num_frames == F and take.read_mesh("GroundTruth", F - 1, F).shape == (1, V, 3)
    else:
        _assert_intact(path, before, pts)
    if sig == signal.SIGTERM:
        assert proc.returncode in (0, 130)
        assert leftovers == []  # cleaned up on the way out
    else:
        assert proc.returncode == -signal.SIGKILL
        # a killed process cannot clean up; its temporary file is hidden, never under the take's name
        assert all(p.name.startswith(".T1.") and ".tmp" in p.name for p in leftovers)
        assert Dataset.open(folder.parent).subject("S1").takes() == ["T1"]
