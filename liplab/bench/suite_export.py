"""`liplab bench export`: USD export of a 3,000-frame take of a 10,000-vertex mesh.

Target (issue 8): the export (read the take, vertex normals, author points + extent + normals per
frame, write the file atomically) takes under 5 s. The reference is the straightforward exporter: per
frame, normals by np.cross + np.add.at, and ``attr.Set(Vt.Vec3fArray(array.tolist()), t)``; it is
timed on fewer frames and extrapolated per frame (stated in the report), in the same run.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

from liplab.bench import Row, Section

NAME = "export"
HELP = "USD export of a take (3,000 frames x 10,000 vertices) vs per-frame .tolist() authoring"


def reference_export(take, which: str, out: Path, frames: int) -> None:
    """The straightforward exporter, on the first ``frames`` frames: per-frame reads, normals and Sets."""
    from pxr import Gf, Sdf, Usd, UsdGeom, Vt

    faces = take.read_faces(which)
    layer = Sdf.Layer.CreateAnonymous("ref.usdc")
    stage = Usd.Stage.Open(layer)
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    mesh = UsdGeom.Mesh.Define(stage, "/Take/Geometry/Mesh")
    mesh.CreateFaceVertexCountsAttr().Set(Vt.IntArray([3] * len(faces)))
    mesh.CreateFaceVertexIndicesAttr().Set(Vt.IntArray(faces.reshape(-1).tolist()))
    pa, ea, na = mesh.CreatePointsAttr(), mesh.CreateExtentAttr(), mesh.CreateNormalsAttr()
    for i in range(frames):
        p = take.read_mesh(which, i, i + 1)[0]
        fn = np.cross(p[faces[:, 1]] - p[faces[:, 0]], p[faces[:, 2]] - p[faces[:, 0]])
        vn = np.zeros_like(p)
        for k in range(3):
            np.add.at(vn, faces[:, k], fn)
        vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-30)
        t = Usd.TimeCode(take.start + i)
        pa.Set(Vt.Vec3fArray(p.tolist()), t)
        na.Set(Vt.Vec3fArray(vn.tolist()), t)
        ea.Set(Vt.Vec3fArray([Gf.Vec3f(*p.min(0).tolist()), Gf.Vec3f(*p.max(0).tolist())]), t)
    layer.Export(str(out))


def _once(fn, cpu: list | None = None) -> float:
    """Wall time of one call (its CPU time, all threads, appended to ``cpu``)."""
    c0, t0 = time.process_time(), time.perf_counter()
    fn()
    wall = time.perf_counter() - t0
    if cpu is not None:
        cpu.append(time.process_time() - c0)
    return wall


def _priority_note() -> str:
    """The scheduler priority of this run, when it was raised above the other jobs of a shared machine."""
    try:
        auto = Path("/proc/self/autogroup").read_text().split()
        group_nice = int(auto[auto.index("nice") + 1])
    except (OSError, ValueError, IndexError):
        group_nice = 0
    own = os.nice(0) if hasattr(os, "nice") else 0
    if group_nice == 0 and own == 0:
        return ""
    return f" (this run's priority: nice {own}, scheduler autogroup nice {group_nice})"


def run(quick: bool) -> Section:
    from pxr import Usd, UsdGeom

    from liplab.bench.suite_io import grid_sequence
    from liplab.camera import PinholeCamera
    from liplab.dataset import Dataset, Take
    from liplab.dataset.export import export_take, surface_distance
    from liplab.dataset.validate import usd_validation_errors

    frames, side, n_ref, n_err, clip = (300, 45, 30, 30, 100) if quick else (3000, 100, 100, 100, 500)
    V = side * side
    pts, faces = grid_sequence(frames, side)
    section = Section(NAME, f"USD export: one take of {frames:,} frames x {V:,} vertices")
    with tempfile.TemporaryDirectory(prefix="liplab-bench-export-") as tmp:
        tmp = Path(tmp)
        take = Dataset.create(tmp / "ds").add_subject("S1").create_take("T1", fps=30)
        take.write_mesh("GroundTruth", pts, faces)
        take.write_camera(PinholeCamera.look_at([0, 0, 60], [0, 0, 0], fx=1000, width=640, height=480,
                                                name="mono"))
        take.save()
        take = Take.open(take.path)
        out = tmp / "take.usdc"

        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        cpu: list[float] = []
        runs = [_once(lambda: export_take(take, out, overwrite=True, validate=False), cpu) for _ in range(3)]
        t_export = min(runs)
        size_mb = out.stat().st_size / 1e6
        t_validate = _once(lambda: usd_validation_errors(out))
        n_errors = sum(1 for e in usd_validation_errors(out) if e[0] == "error")
        stage = Usd.Stage.Open(str(out))
        pa = UsdGeom.Mesh(stage.GetPrimAtPath("/Take/Geometry/GroundTruth")).GetPointsAttr()
        exact = all(np.array_equal(np.asarray(pa.Get(i)), pts[i]) for i in (0, frames // 2, frames - 1))
        del pa, stage
        t_clips = _once(lambda: export_take(take, tmp / "clips.usdc", clips=clip, validate=False))
        t_usdz = _once(lambda: export_take(take, tmp / "take.usdz", validate=False))
        t_no_normals = _once(lambda: export_take(take, out, overwrite=True, validate=False, normals=False))

        t_ref = _once(lambda: reference_export(take, "GroundTruth", tmp / "ref.usdc", n_ref)) / n_ref * frames

        # error map: distance of a perturbed copy to the truth surface, per frame
        rng = np.random.default_rng(0)
        noisy = pts[:n_err] + rng.normal(0, 0.05, pts[:n_err].shape).astype(np.float32)
        t_err = _once(lambda: surface_distance(noisy, pts[:n_err], faces))

    T = len(faces)
    section.rows += [
        Row(f"export take ({frames:,} x {V:,}: points + extent + normals, .usdc, atomic)  vs  per-frame "
            f".tolist() Set", t_export, "s", reference=t_ref, target="< 5 s",
            passed=t_export < 5.0 if not quick else None),
        Row("same without normals (--no-normals)", t_no_normals, "s"),
        Row(f"same as value clips of {clip} frames (--clips {clip})", t_clips, "s"),
        Row("same packaged as .usdz", t_usdz, "s"),
        Row("pxr.UsdValidation of the export (all registered validators)", t_validate, "s"),
        Row(f"error map, surface distance ({V:,} vertices vs {T:,} truth triangles)", n_err / t_err, "frames/s"),
    ]
    section.notes += [
        f"export file {size_mb:,.0f} MB; points read back bit-exact: {'yes' if exact else 'NO'}; "
        f"UsdValidation errors: {n_errors}",
        f"export = export_take(validate=False): read the take, vertex normals (2 threads, overlapped with "
        f"authoring), author every sample, write beside the output and rename; best of 3 "
        f"(runs: {', '.join(f'{t:.2f}' for t in runs)} s wall, {', '.join(f'{t:.2f}' for t in cpu)} s CPU "
        f"of all threads; 1-minute load average {load:.1f} on {os.cpu_count()} CPUs when the runs started"
        f"{_priority_note()}); "
        "the validation row is the separate cost of export_take's default validate=True",
        f"reference: the straightforward exporter (per-frame read, np.cross + np.add.at normals, "
        f"Vt.Vec3fArray(array.tolist()) Sets) timed on {n_ref} frames and extrapolated to {frames:,}",
        "error map: one Open3D RaycastingScene per frame (BVH build + compute_distance)",
    ]
    return section
