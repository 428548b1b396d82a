"""`liplab bench io`: writing and reading a take vs reading per-frame OBJ files with Open3D.

Targets (issue 2): a take of 3,000 frames x 10,000 vertices is written in
under 5 s and read back fully in under 2 s, and reading it is at least 10x
faster than reading the same frames from a folder of OBJ files with Open3D.
Writing 3,000 OBJ files of that size would take minutes, so the reference
reads a subset of real OBJ files and extrapolates per frame (stated in the
report).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from liplab.bench import Row, Section, best_time

NAME = "io"
HELP = "take write/read speed (3,000 frames x 10,000 vertices) vs OBJ + Open3D"


def grid_sequence(frames: int, side: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(frames, side*side, 3) float32 points of a waving 20 cm sheet and its (T, 3) triangles."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.linspace(-10, 10, side), np.linspace(-10, 10, side))
    base = np.stack([u.ravel(), v.ravel(), np.zeros(side * side)], axis=1).astype(np.float32)
    phase = rng.uniform(0, 2 * np.pi, size=frames).astype(np.float32)
    t = np.arange(frames, dtype=np.float32)[:, None]
    z = np.sin(0.3 * base[None, :, 0] + 0.05 * t + phase[:, None]) * np.cos(0.2 * base[None, :, 1])
    pts = np.repeat(base[None], frames, axis=0)
    pts[:, :, 2] = z
    idx = np.arange(side * side).reshape(side, side)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)]).astype(np.int32)
    return pts, faces


def _evict(path: Path) -> bool:
    """Drop ``path`` from the OS page cache (fsync + POSIX_FADV_DONTNEED); False where unsupported."""
    import os

    if not hasattr(os, "posix_fadvise"):
        return False
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)
    return True


def _times(fn, repeat: int) -> list[float]:
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def run(quick: bool) -> Section:
    import open3d as o3d

    from liplab.dataset import Dataset, Take
    from liplab.dataset.meshio import read_obj, write_obj

    frames, side, n_obj = (300, 45, 20) if quick else (3000, 100, 60)
    V = side * side
    pts, faces = grid_sequence(frames, side)
    section = Section(NAME, f"Dataset I/O: one take of {frames:,} frames x {V:,} vertices")
    with tempfile.TemporaryDirectory(prefix="liplab-bench-io-") as tmp:
        tmp = Path(tmp)
        ds = Dataset.create(tmp / "ds")
        subj = ds.add_subject("S1")

        def write():
            take = subj.create_take("T1", fps=30, overwrite=True)
            take.write_mesh("GroundTruth", pts, faces)
            take.save()

        write_times = _times(write, 2)
        t_write = min(write_times)
        size_mb = (subj.dir / "T1.usdc").stat().st_size / 1e6
        out = {}

        def read():
            out["pts"] = Take.open(subj.dir / "T1.usdc").read_mesh("GroundTruth")

        take_file = subj.dir / "T1.usdc"
        cold = _evict(take_file)
        t_cold = _times(read, 1)[0] if cold else None
        read_times = _times(read, 3)
        t_read = min(read_times)
        exact = bool(np.array_equal(out.pop("pts"), pts))

        obj_dir = tmp / "objs"
        obj_dir.mkdir()
        files = [obj_dir / f"frame_{i:05d}.obj" for i in range(n_obj)]
        for i, f in enumerate(files):
            write_obj(f, pts[i], faces)
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            def read_open3d():
                for f in files:
                    np.asarray(o3d.io.read_triangle_mesh(str(f)).vertices, dtype=np.float32)

            t_o3d = best_time(read_open3d, repeat=2) / n_obj * frames
        t0 = time.perf_counter()
        memo: dict = {}
        for f in files:
            read_obj(f, with_uv=False, face_memo=memo)
        t_ours_obj = (time.perf_counter() - t0) / n_obj * frames

    section.rows += [
        Row(f"write take ({frames:,} x {V:,}, mesh + atomic save)", t_write, "s", target="< 5 s",
            passed=t_write < 5.0 if not quick else None),
        Row("read take fully -> (F, V, 3) float32  vs  OBJ folder read with Open3D", t_read, "s",
            reference=t_o3d, target="< 2 s and >= 10x",
            passed=(t_read < 2.0 and t_o3d / t_read >= 10) if not quick else None),
    ]
    if t_cold is not None:
        section.rows.append(Row("read take fully, cold (file evicted from the page cache first)", t_cold, "s",
                                reference=t_o3d, target="< 2 s", passed=t_cold < 2.0 if not quick else None))
    section.rows += [
        Row("read OBJ folder with liplab's OBJ reader (convert meshes)  vs  Open3D", t_ours_obj, "s",
            reference=t_o3d),
    ]
    section.notes += [
        f"take file {size_mb:,.0f} MB (crate .usdc); read back bit-exact: {'yes' if exact else 'NO'}",
        f"OBJ reference: {n_obj} real OBJ files ({V:,} vertices each) read with "
        f"open3d.io.read_triangle_mesh (warm, like the warm take reads), time per file extrapolated to "
        f"{frames:,} frames",
        "write = Take.write_mesh + Take.save (temporary file + rename), best of 2 "
        f"(runs: {', '.join(f'{t:.2f}' for t in write_times)} s); read = Take.open + read_mesh, best of 3 "
        f"(runs: {', '.join(f'{t:.3f}' for t in read_times)} s), warm (file in the page cache); the cold read "
        "evicts the file with posix_fadvise(DONTNEED) first",
    ]
    return section
