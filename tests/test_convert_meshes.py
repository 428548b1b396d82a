"""`liplab convert meshes|npz|export-mesh`, driven as a user would, with the bad inputs of issue 2."""

from __future__ import annotations

import numpy as np
import pytest

from liplab.dataset import Dataset
from liplab.dataset.meshio import read_obj, write_obj, write_ply


def _sequence(F=5, side=5, seed=0):
    """A small waving grid: (F, V, 3) float32 with full-precision values, (T, 3) faces."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.arange(side), np.arange(side))
    base = np.stack([u.ravel(), v.ravel(), np.zeros(side * side)], 1)
    pts = (base[None] + rng.standard_normal((F, side * side, 3)) * 0.37).astype(np.float32)
    idx = np.arange(side * side).reshape(side, side)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)])
    return pts, faces


def _write_folder(folder, pts, faces, fmt="obj", names=None):
    folder.mkdir(parents=True, exist_ok=True)
    writer = write_obj if fmt == "obj" else write_ply
    for i in range(len(pts)):
        name = names[i] if names else f"frame{i + 1}.{fmt}"  # frame1..frameN: natural sort matters at 10
        writer(folder / name, pts[i], faces)
    return folder


def _take(ds, subject="S1", take="T1"):
    return Dataset.open(ds).subject(subject).take(take)


@pytest.mark.parametrize("fmt", ["obj", "ply"])
def test_meshes_to_take_to_npz_exact(cli, tmp_path, fmt):
    pts, faces = _sequence(F=12)
    folder = _write_folder(tmp_path / "in", pts, faces, fmt)
    ds = tmp_path / "ds"
    code, _, err = cli("convert", "meshes", folder, "--dataset", ds, "--subject", "S1", "--take", "T1",
                       "--as", "GroundTruth", "--fps", "50")
    assert code == 0, err
    assert "wrote GroundTruth: 12 frames x 25 vertices, 32 triangles" in err
    take = _take(ds)
    assert take.fps == 50 and take.num_frames == 12
    got = take.read_mesh("GroundTruth")
    assert np.array_equal(got, pts)  # natural sort: frame2 before frame10, float32 exact
    assert np.array_equal(take.read_faces("GroundTruth"), faces)
    code, _, err = cli("convert", "export-mesh", tmp_path / "out.npz", "--dataset", ds, "--subject", "S1",
                       "--take", "T1")
    assert code == 0, err
    with np.load(tmp_path / "out.npz") as z:
        assert np.array_equal(z["points"], pts) and np.array_equal(z["faces"], faces)
        assert float(z["fps"]) == 50 and int(z["start"]) == 0


@pytest.mark.parametrize("fmt", ["obj", "ply"])
def test_export_sequence_and_reimport(cli, tmp_path, fmt):
    pts, faces = _sequence(F=4)
    np.savez(tmp_path / "in.npz", points=pts, faces=faces)
    ds = tmp_path / "ds"
    assert cli("convert", "npz", tmp_path / "in.npz", "--dataset", ds, "--subject", "S1", "--take", "T1")[0] == 0
    out = tmp_path / "seq"
    code, _, err = cli("convert", "export-mesh", out, "--format", fmt, "--frames", "1:4", "--dataset", ds,
                       "--subject", "S1", "--take", "T1")
    assert code == 0, err
    assert sorted(p.name for p in out.iterdir()) == [f"GroundTruth_{i:06d}.{fmt}" for i in (1, 2, 3)]
    code, _, err = cli("convert", "meshes", out, "--dataset", ds, "--subject", "S1", "--take", "T2")
    assert code == 0, err
    assert np.array_equal(_take(ds, take="T2").read_mesh("GroundTruth"), pts[1:4])
    code, _, err = cli("convert", "export-mesh", out, "--format", fmt, "--dataset", ds, "--subject", "S1",
                       "--take", "T1")
    assert code == 2 and "not empty" in err


def test_add_tracker_mesh_with_pose_and_weights(cli, tmp_path):
    pts, faces = _sequence(F=6)
    ds = tmp_path / "ds"
    cli("convert", "meshes", _write_folder(tmp_path / "gt", pts, faces), "--dataset", ds, "--subject", "S1",
        "--take", "T1")
    rng = np.random.default_rng(1)
    pose = np.tile(np.eye(4), (6, 1, 1))
    weights = rng.random((6, 75)).astype(np.float32)
    np.savez(tmp_path / "tracker.npz", points=pts[:, :10] * 1.5, faces=faces[:4] % 10, pose=pose, weights=weights)
    args = ["convert", "npz", tmp_path / "tracker.npz", "--dataset", ds, "--subject", "S1", "--take", "T1",
            "--as", "Coarse"]
    code, _, err = cli(*args)
    assert code == 2 and "--add" in err  # an existing take is never modified without being asked
    code, _, err = cli(*args, "--add")
    assert code == 0, err
    take = _take(ds)
    assert take.meshes() == ["GroundTruth", "Coarse"]
    assert np.array_equal(take.read_frame_data("Tracker/Coarse", "weights"), weights)
    assert np.array_equal(take.read_frame_data("Tracker/Coarse", "pose"), pose)
    code, _, err = cli(*args, "--add")
    assert code == 2 and "already has a Coarse mesh" in err
    assert cli(*args, "--add", "--overwrite")[0] == 0
    # frame-count mismatch with the meshes already in the take
    np.savez(tmp_path / "short.npz", points=pts[:3], faces=faces)
    code, _, err = cli("convert", "npz", tmp_path / "short.npz", "--dataset", ds, "--subject", "S1", "--take",
                       "T1", "--as", "Corrected/rbf", "--add")
    assert code == 2 and "has 3 frames but take T1 has 6" in err


def test_overwrite_rules_leave_existing_take_untouched(cli, tmp_path):
    pts, faces = _sequence(F=3)
    ds = tmp_path / "ds"
    folder = _write_folder(tmp_path / "a", pts, faces)
    base = ["--dataset", ds, "--subject", "S1", "--take", "T1"]
    assert cli("convert", "meshes", folder, *base)[0] == 0
    path = ds / "S1" / "T1.usdc"
    before = path.read_bytes()
    code, _, err = cli("convert", "meshes", folder, *base)
    assert code == 2 and "already exists" in err and "--overwrite" in err
    assert path.read_bytes() == before
    folder2 = _write_folder(tmp_path / "b", pts[:2] * 2, faces)
    assert cli("convert", "meshes", folder2, *base, "--overwrite")[0] == 0
    assert np.array_equal(_take(ds).read_mesh("GroundTruth"), pts[:2] * 2)


def _bad_case(tmp_path, case):
    pts, faces = _sequence(F=3)
    folder = tmp_path / case
    if case == "missing":
        return folder, "not found"
    if case == "empty":
        folder.mkdir()
        return folder, "no .obj or .ply files"
    _write_folder(folder, pts, faces)
    f2 = folder / "frame2.obj"
    if case == "vertex_count":
        write_obj(f2, pts[1, :-1], faces[:-2])
        return folder, "frame2.obj has 24 vertices but frame1.obj has 25"
    if case == "faces":
        write_obj(f2, pts[1], faces[::-1])
        return folder, "frame2.obj has different faces"
    if case == "nan":
        p = pts[1].copy()
        p[3, 1] = np.nan
        write_obj(f2, p, faces)
        return folder, "frame2.obj has NaN or Inf"
    if case == "inf":
        lines = f2.read_text().splitlines()
        lines[0] = "v 1 inf 2"
        f2.write_text("\n".join(lines) + "\n")
        return folder, "NaN or Inf"
    if case == "truncated_obj":
        data = f2.read_bytes()
        f2.write_bytes(data[: len(data) // 3])
        return folder, "frame2.obj"
    if case == "corrupt_obj":
        f2.write_bytes(b"\x00\x01\x02garbage" * 50)
        return folder, "not a text OBJ"
    if case == "truncated_ply":
        for f in folder.iterdir():
            f.unlink()
        _write_folder(folder, pts, faces, "ply")
        p2 = folder / "frame2.ply"
        data = p2.read_bytes()
        p2.write_bytes(data[: len(data) - 40])
        return folder, "frame2.ply: could read"
    if case == "not_ply":
        for f in folder.iterdir():
            f.unlink()
        _write_folder(folder, pts, faces, "ply")
        (folder / "frame3.ply").write_bytes(b"garbage")
        return folder, "not a PLY file"
    raise AssertionError(case)


@pytest.mark.parametrize("case", ["missing", "empty", "vertex_count", "faces", "nan", "inf", "truncated_obj",
                                  "corrupt_obj", "truncated_ply", "not_ply"])
def test_bad_mesh_inputs_one_line_error_and_no_change(cli, tmp_path, case):
    pts, faces = _sequence(F=3)
    ds = tmp_path / "ds"
    good = _write_folder(tmp_path / "good", pts, faces)
    base = ["--dataset", ds, "--subject", "S1", "--take", "T1"]
    assert cli("convert", "meshes", good, *base)[0] == 0
    before = (ds / "S1" / "T1.usdc").read_bytes()
    folder, expected = _bad_case(tmp_path, case)
    code, out, err = cli("convert", "meshes", folder, *base, "--overwrite")
    assert code == 2, err
    lines = [ln for ln in err.splitlines() if ln.startswith("liplab: error:")]
    assert len(lines) == 1 and expected in lines[0], err
    assert "Traceback" not in err
    assert (ds / "S1" / "T1.usdc").read_bytes() == before
    assert sorted(p.name for p in (ds / "S1").iterdir()) == ["T1.usdc", "subject.usda"]


def test_quads_triangulated_with_warning_or_refused(cli, tmp_path):
    folder = tmp_path / "quads"
    folder.mkdir()
    for i in range(2):
        (folder / f"q{i}.obj").write_text(
            f"v 0 0 {i}\nv 1 0 {i}\nv 1 1 {i}\nv 0 1 {i}\nv 2 2 2\nf 1 2 3 4\nf 2 5 3\n")
    base = ["--dataset", tmp_path / "ds", "--subject", "S1", "--take", "T1"]
    code, _, err = cli("convert", "meshes", folder, *base, "--no-triangulate")
    assert code == 2 and "not triangles" in err
    code, _, err = cli("convert", "meshes", folder, *base)
    assert code == 0 and "warning" in err and "triangulated" in err
    take = _take(tmp_path / "ds")
    assert take.read_faces("GroundTruth").tolist() == [[0, 1, 2], [0, 2, 3], [1, 4, 2]]


def test_obj_reader_keeps_vertex_order_and_reads_uv(tmp_path):
    # Open3D's OBJ import would renumber these vertices by first use; ours keeps the file's order.
    (tmp_path / "o.obj").write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 2 2 2\nvt 0 0\nvt 1 0\nvt 1 1\n"
                                    "f 5/1 4/2 3/3\nf 1/1 2/2 3/3\nf -5/1 -3/2 -2/3\n")
    m = read_obj(tmp_path / "o.obj")
    assert m.points[:, 0].tolist() == [0, 1, 1, 0, 2]
    assert m.faces.tolist() == [[4, 3, 2], [0, 1, 2], [0, 2, 3]]
    assert m.uv.shape == (3, 3, 2) and m.uv[0, 1].tolist() == [1, 0]


def test_npz_bad_inputs(cli, tmp_path):
    base = ["--dataset", tmp_path / "ds", "--subject", "S1", "--take", "T1"]
    pts, faces = _sequence(F=2)
    np.savez(tmp_path / "nofaces.npz", points=pts)
    (tmp_path / "corrupt.npz").write_bytes(b"PK\x03\x04 not really a zip")
    bad = pts.copy()
    bad[1, 0, 0] = np.inf
    np.savez(tmp_path / "inf.npz", points=bad, faces=faces)
    np.savez(tmp_path / "badfaces.npz", points=pts, faces=faces + 100)
    cases = {"nofaces.npz": "missing array(s) faces", "corrupt.npz": "corrupt", "inf.npz": "frame 1 has NaN",
             "badfaces.npz": "face indices", "none.npz": "not found"}
    for name, msg in cases.items():
        code, _, err = cli("convert", "npz", tmp_path / name, *base)
        assert code == 2 and msg in err, (name, err)
    assert not (tmp_path / "ds" / "S1" / "T1.usdc").exists()


def test_units_conversion(cli, tmp_path):
    pts, faces = _sequence(F=2)
    np.savez(tmp_path / "mm.npz", points=pts * 10, faces=faces)
    code, _, err = cli("convert", "npz", tmp_path / "mm.npz", "--units", "mm", "--dataset", tmp_path / "ds",
                       "--subject", "S1", "--take", "T1")
    assert code == 0, err
    assert np.allclose(_take(tmp_path / "ds").read_mesh("GroundTruth"), pts, atol=1e-5)


def test_binary_triangle_ply_read_without_open3d_as_open3d_reads_it(tmp_path):
    """liplab's own PLY (and other binary triangle PLYs: double coordinates, big-endian, extra vertex
    properties, per-vertex or per-face UVs) is read by numpy to the very arrays the Open3D path returns;
    anything else (polygons, ASCII, damage) still goes through Open3D."""
    from liplab.dataset import meshio

    pts, faces = _sequence(F=1)
    rng = np.random.default_rng(1)
    write_ply(tmp_path / "plain.ply", pts[0], faces)
    write_ply(tmp_path / "st.ply", pts[0], faces, uv=rng.uniform(size=(len(pts[0]), 2)))
    write_ply(tmp_path / "texcoord.ply", pts[0], faces, uv=rng.uniform(size=(len(faces), 3, 2)))
    for order, fmt in (("<", "binary_little_endian"), (">", "binary_big_endian")):
        v = np.empty(len(pts[0]), [(c, order + "f8") for c in "xyz"] + [("nx", order + "f4")])
        for i, c in enumerate("xyz"):
            v[c] = pts[0][:, i].astype(np.float64) * 1.1
        f = np.empty(len(faces), [("n", "u1"), ("i", order + "u4", (3,))])
        f["n"], f["i"] = 3, faces
        head = (f"ply\nformat {fmt} 1.0\nelement vertex {len(v)}\nproperty double x\nproperty double y\n"
                f"property double z\nproperty float nx\nelement face {len(f)}\nproperty list uchar uint vertex_indices\n"
                f"end_header\n")
        (tmp_path / f"double{order == '<'}.ply").write_bytes(head.encode() + v.tobytes() + f.tobytes())
    for path in sorted(tmp_path.glob("*.ply")):
        fast = meshio._read_binary_triangles(path)
        assert fast is not None, path
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(meshio, "_read_binary_triangles", lambda p: None)
            slow = meshio.read_ply(path)
        for k in ("points", "faces", "uv"):
            a, b = getattr(fast, k), getattr(slow, k)
            assert (a is None) == (b is None) and (a is None or (a.dtype == b.dtype and np.array_equal(a, b))), (path, k)
        assert fast.triangulated == slow.triangulated == 0
    # a quad PLY (polygons), an ASCII one and a truncated one are left to Open3D
    quads = tmp_path / "other"
    quads.mkdir()
    (quads / "quad.ply").write_text("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
                                    "property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
                                    "end_header\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n")
    data = (tmp_path / "plain.ply").read_bytes()
    (quads / "cut.ply").write_bytes(data[:-10])
    for p in quads.iterdir():
        assert meshio._read_binary_triangles(p) is None, p
    assert meshio.read_ply(quads / "quad.ply").triangulated == 1
