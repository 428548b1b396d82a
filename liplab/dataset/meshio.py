"""Per-frame mesh files (OBJ, PLY) in and out, and mesh sequences of one topology.

PLY files are read with Open3D, except binary triangle PLY files (liplab's own, most tools'), which
a numpy reader here reads to the same arrays without importing Open3D. OBJ files are read by a small vectorized
reader here, because Open3D 0.20 imports OBJ through ASSIMP, which renumbers
vertices in order of first use by a face and splits them at UV seams: vertex
ids would no longer match the user's files (landmarks, masks and
correspondences index vertices). Writers emit float32 coordinates with 9
significant digits (OBJ) or raw float32 (binary PLY), so export -> import is
exact.
"""

from __future__ import annotations

import io
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from liplab.errors import InputError
from liplab.log import progress, warn

MESH_SUFFIXES = (".obj", ".ply")
_SLASH_RE = re.compile(rb"/[^\s]*")


@dataclass
class MeshFile:
    """One mesh read from disk: points (V, 3) float64, faces (T, 3) int32, optional per-corner uv (T, 3, 2),
    and how many polygons with more than 3 corners were fan-triangulated."""

    points: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    triangulated: int = 0


def natural_key(s: str):
    """Sort key that orders embedded numbers numerically ("S2" < "S10", "frame9" < "frame10")."""
    return [int(tok) if tok.isdigit() else tok.lower() for tok in re.split(r"(\d+)", str(s))]


def _floats(tokens: list[bytes], path: Path, what: str) -> np.ndarray:
    try:
        return np.array(tokens, dtype=np.float64)
    except ValueError:
        bad = next((t for t in tokens if not _is_float(t)), b"?")
        raise InputError(f"{path}: {what} has a non-numeric value {bad[:20]!r} (corrupt OBJ?)") from None


def _is_float(tok: bytes) -> bool:
    try:
        float(tok)
        return True
    except ValueError:
        return False


def read_obj(path: str | os.PathLike, *, with_uv: bool = True, face_memo: dict | None = None) -> MeshFile:
    """Read a Wavefront OBJ (v / vt / f records; polygons are fan-triangulated), keeping vertex order.

    ``face_memo`` (a dict shared across the frames of a sequence) skips re-parsing face records that are
    byte-identical to an earlier file's, the common case for a fixed-topology sequence.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as err:
        raise InputError(f"cannot read {path}: {err.strerror}") from None
    if b"\x00" in data[:4096]:
        raise InputError(f"{path} is not a text OBJ file (binary data)")
    lines = data.splitlines()
    vlines = [line[2:] for line in lines if line[:2] in (b"v ", b"v\t")]
    if not vlines:
        raise InputError(f"{path}: no vertices (empty or corrupt OBJ)")
    counts = [len(line.split()) for line in vlines]
    c0 = counts[0]
    if min(counts) < 3:
        i = counts.index(min(counts))
        raise InputError(f"{path}: vertex {i + 1} has {counts[i]} coordinates (truncated or corrupt OBJ)")
    if max(counts) == c0 == min(counts):
        pts = _floats(b" ".join(vlines).split(), path, "vertex data").reshape(-1, c0)[:, :3]
    else:  # mixed "v x y z" / "v x y z w" / colours: per-line
        pts = np.array([_floats(line.split()[:3], path, "vertex data") for line in vlines])
    nv = len(pts)
    flines = [line[2:] for line in lines if line[:2] in (b"f ", b"f\t")]
    if not flines:
        raise InputError(f"{path}: no faces (point cloud, empty or truncated OBJ)")
    block = b"\n".join(flines)
    if face_memo is not None and face_memo.get("nv") == nv and face_memo.get("block") == block:
        faces, triangulated = face_memo["faces"], face_memo["triangulated"]
        uv = _obj_uv(lines, flines, face_memo["fcounts"], path) if with_uv else None
        return MeshFile(points=pts, faces=faces, uv=uv, triangulated=triangulated)
    stripped = _SLASH_RE.sub(b"", block).split(b"\n")
    fcounts = np.array([len(line.split()) for line in stripped])
    if fcounts.min() < 3:
        i = int(np.argmin(fcounts))
        raise InputError(f"{path}: face {i + 1} has {fcounts[i]} corners (truncated or corrupt OBJ)")
    try:
        flat = np.array(b" ".join(stripped).split(), dtype=np.int64)
    except ValueError:
        raise InputError(f"{path}: face records have non-integer indices (corrupt OBJ)") from None
    if np.any(flat == 0) or np.any(flat > nv) or np.any(flat < -nv):
        raise InputError(f"{path}: face indices out of range 1..{nv} (truncated or corrupt OBJ)")
    flat = np.where(flat > 0, flat - 1, nv + flat)  # OBJ is 1-based; negative = relative to the end
    faces, triangulated = _fan(flat, fcounts)
    faces = faces.astype(np.int32)
    if face_memo is not None:
        face_memo.update(nv=nv, block=block, faces=faces, triangulated=triangulated, fcounts=fcounts)
    uv = None
    if with_uv:
        uv = _obj_uv(lines, flines, fcounts, path)
    return MeshFile(points=pts, faces=faces, uv=uv, triangulated=triangulated)


def _fan(flat: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, int]:
    """Fan-triangulate polygons given as a flat index list and per-polygon corner counts."""
    if np.all(counts == 3):
        return flat.reshape(-1, 3), 0
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    ntri = counts - 2
    poly = np.repeat(np.arange(len(counts)), ntri)
    k = np.arange(ntri.sum()) - np.repeat(np.cumsum(ntri) - ntri, ntri)  # 0..n-3 within each polygon
    s = starts[poly]
    tri = np.stack([flat[s], flat[s + k + 1], flat[s + k + 2]], axis=1)
    return tri, int(np.sum(counts > 3))


def _obj_uv(lines: list[bytes], flines: list[bytes], fcounts: np.ndarray, path: Path) -> np.ndarray | None:
    vtl = [line[3:] for line in lines if line[:3] in (b"vt ", b"vt\t")]
    if not vtl:
        return None
    toks = [tok.split(b"/") for line in flines for tok in line.split()]
    if not all(len(t) >= 2 and t[1] for t in toks):
        return None  # some corners have no texture coordinate: ignore uv
    vt = np.array([_floats(line.split()[:2], path, "texture coordinates") for line in vtl])
    idx = np.array([int(t[1]) for t in toks], dtype=np.int64)
    n = len(vt)
    if np.any(idx == 0) or np.any(idx > n) or np.any(idx < -n):
        raise InputError(f"{path}: texture coordinate indices out of range 1..{n}")
    idx = np.where(idx > 0, idx - 1, n + idx)
    tri, _ = _fan(idx, fcounts)
    return vt[tri].astype(np.float32)


def _ply_header(path: Path) -> dict:
    with open(path, "rb") as f:
        head = f.read(65536)
    if not head.startswith(b"ply"):
        raise InputError(f"{path} is not a PLY file (no 'ply' magic)")
    end = head.find(b"end_header")
    if end < 0:
        raise InputError(f"{path}: PLY header is truncated or corrupt")
    counts = {}
    for line in head[:end].decode("latin-1").splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[0] == "element":
            try:
                counts[parts[1]] = int(parts[2])
            except ValueError:
                raise InputError(f"{path}: corrupt PLY header line {line!r}") from None
    return counts


def read_ply(path: str | os.PathLike) -> MeshFile:
    """Read a PLY triangle mesh (vertex order is kept; polygons come back triangulated).

    A binary PLY of triangles (what liplab and most tools write) is read here with numpy
    (:func:`_read_binary_triangles`: the same arrays Open3D returns, without importing Open3D, which
    costs seconds per process); everything else (ASCII, polygons, unusual layouts, damaged files) with
    Open3D."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"mesh file not found: {path}")
    declared = _ply_header(path)
    direct = _read_binary_triangles(path)
    if direct is not None:
        return direct
    import open3d as o3d

    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh = o3d.io.read_triangle_mesh(str(path))
    pts = np.asarray(mesh.vertices)
    faces = np.asarray(mesh.triangles)
    nv, nf = declared.get("vertex", 0), declared.get("face", 0)
    if len(pts) == 0 or len(pts) != nv:
        raise InputError(f"{path}: could read {len(pts)} of {nv} vertices (truncated or corrupt PLY)")
    if nf == 0:
        raise InputError(f"{path}: no faces (point cloud or empty PLY)")
    if len(faces) < nf:
        raise InputError(f"{path}: could read {len(faces)} of {nf} faces (truncated or corrupt PLY)")
    uv = None
    if mesh.has_triangle_uvs():
        tuv = np.asarray(mesh.triangle_uvs, dtype=np.float32)
        if len(tuv) == 3 * len(faces):
            uv = tuv.reshape(-1, 3, 2)
    if uv is None:  # Open3D 0.20 reads no PLY texture coordinates: read them here
        uv = _ply_uv(path, faces)
    return MeshFile(points=pts, faces=faces.astype(np.int32), uv=uv, triangulated=int(len(faces) > nf))


# PLY scalar types -> numpy (the spec's names and the sized aliases)
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
# per-vertex texture coordinate names in use (MeshLab, Blender, Assimp, PCL)
_PLY_VERTEX_UV = (("s", "t"), ("u", "v"), ("texture_u", "texture_v"), ("texture_s", "texture_t"))


def _ply_layout(path: Path):
    """(format, [(element, count, [(property, type | ("list", count type, item type))])], body offset)."""
    data = path.read_bytes()
    end = data.find(b"end_header")
    if end < 0:
        raise InputError(f"{path}: PLY header is truncated or corrupt")
    body = data.index(b"\n", end) + 1
    fmt, elements = None, []
    for line in data[:end].decode("latin-1").splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "format":
            fmt = parts[1]
        elif parts[0] == "element" and len(parts) == 3:
            elements.append((parts[1], int(parts[2]), []))
        elif parts[0] == "property" and elements:
            if parts[1] == "list" and len(parts) == 5:
                elements[-1][2].append((parts[4], ("list", parts[2], parts[3])))
            elif len(parts) == 3:
                elements[-1][2].append((parts[2], parts[1]))
    return fmt, elements, data, body


def _read_binary_triangles(path: Path) -> MeshFile | None:
    """A binary PLY with exactly a ``vertex`` element (float or double ``x y z``) and a ``face`` element whose
    ``vertex_indices`` lists all have 3 valid indices, read with numpy: points float64, faces int32 and
    texture coordinates, as :func:`read_ply` returns them through Open3D. None for any other file (Open3D
    reads it, and reports its defects)."""
    try:
        fmt, elements, data, body = _ply_layout(path)
    except (ValueError, UnicodeDecodeError):
        return None
    if fmt not in ("binary_little_endian", "binary_big_endian") or sorted(e[0] for e in elements) != ["face", "vertex"]:
        return None
    types = {name: dict(plist) for name, _, plist in elements}
    counts = {name: count for name, count, _ in elements}
    if any(types["vertex"].get(c) not in ("float", "float32", "double", "float64") for c in "xyz") \
            or not isinstance(types["face"].get("vertex_indices"), tuple) or not counts["vertex"] or not counts["face"]:
        return None
    try:
        records = _ply_records(fmt, elements, data, body, wanted=("vertex", "face"))
    except (ValueError, KeyError, IndexError, TypeError):  # truncated, or a type this reader does not know
        return None
    if records is None:
        return None
    v, idx = records["vertex"], records["face"]["vertex_indices"]
    if idx.ndim != 2 or idx.shape[1] != 3 or not np.issubdtype(idx.dtype, np.integer) \
            or idx.min() < 0 or idx.max() >= counts["vertex"]:
        return None
    points = np.stack([np.asarray(v[c], np.float64) for c in "xyz"], axis=1)
    faces = np.ascontiguousarray(idx, dtype=np.int32)
    return MeshFile(points=points, faces=faces, uv=_uv_of_records(path, elements, records, faces), triangulated=0)


def _ply_uv(path: Path, faces: np.ndarray) -> np.ndarray | None:
    """Texture coordinates of a PLY triangle mesh, per corner (T, 3, 2): per-vertex ``s t`` (or ``u v``,
    ``texture_u texture_v``) or the per-face ``texcoord`` list MeshLab writes; None when it has none or
    they cannot be matched to ``faces`` (polygons, whose triangulation order is Open3D's)."""
    try:
        fmt, elements, data, body = _ply_layout(path)
    except (ValueError, UnicodeDecodeError):
        return None
    if not _has_uv(elements):
        return None
    try:
        records = _ply_records(fmt, elements, data, body, wanted=("vertex", "face"))
    except (ValueError, KeyError, IndexError, TypeError):
        records = None
    return _uv_of_records(path, elements, records, faces)


def _has_uv(elements) -> bool:
    props = {name: [p for p, _ in plist] for name, _, plist in elements}
    return any(set(pair) <= set(props.get("vertex", [])) for pair in _PLY_VERTEX_UV) \
        or "texcoord" in props.get("face", [])


def _uv_of_records(path: Path, elements, records: dict | None, faces: np.ndarray) -> np.ndarray | None:
    """The per-corner texture coordinates of :func:`_ply_uv` from the file's parsed ``records``."""
    if not _has_uv(elements):
        return None
    props = {name: [p for p, _ in plist] for name, _, plist in elements}
    vertex_uv = next((pair for pair in _PLY_VERTEX_UV if set(pair) <= set(props.get("vertex", []))), None)
    if records is None:
        warn(f"{path}: texture coordinates not read (faces with different corner counts in a binary PLY)")
        return None
    if vertex_uv is not None:
        v = records["vertex"]
        uv = np.stack([np.asarray(v[vertex_uv[0]], np.float32), np.asarray(v[vertex_uv[1]], np.float32)], axis=1)
        if len(uv) > int(faces.max(initial=-1)):
            return uv[faces]
        return None
    tc = records["face"]["texcoord"]
    idx = records["face"]["vertex_indices"]
    if tc.ndim != 2 or tc.shape[1] != 6 or idx.ndim != 2 or idx.shape[1] != 3 or len(tc) != len(faces) \
            or not np.array_equal(idx, faces):
        return None
    return tc.reshape(-1, 3, 2).astype(np.float32)


def _ply_records(fmt, elements, data: bytes, body: int, wanted) -> dict | None:
    """The records of the ``wanted`` elements of a PLY file as {element: {property: array}}; list
    properties as 2-D arrays (every record must have the same list length, else None)."""
    out = {}
    if fmt == "ascii":
        lines = data[body:].split(b"\n")
        row = 0
        for name, count, plist in elements:
            if name not in wanted:
                row += count
                continue
            cols: dict[str, list] = {p: [] for p, _ in plist}
            for line in lines[row:row + count]:
                tok = line.split()
                i = 0
                for p, typ in plist:
                    if isinstance(typ, tuple):
                        n = int(tok[i])
                        cols[p].append([float(x) for x in tok[i + 1:i + 1 + n]])
                        i += 1 + n
                    else:
                        cols[p].append(float(tok[i]))
                        i += 1
            row += count
            try:
                out[name] = {p: np.asarray(v, np.float64) for p, v in cols.items()}
            except ValueError:  # ragged lists
                return None
        return out
    order = {"binary_little_endian": "<", "binary_big_endian": ">"}.get(fmt)
    if order is None:
        return None
    offset = body
    for name, count, plist in elements:
        fields, pos = [], offset
        for p, typ in plist:   # list lengths of the first record fix the layout of every record
            if isinstance(typ, tuple):
                ct, it = np.dtype(order + _PLY_TYPES[typ[1]]), np.dtype(order + _PLY_TYPES[typ[2]])
                n = int(np.frombuffer(data, ct, 1, pos)[0]) if count else 0
                fields += [(f"{p}__n", ct), (p, it, (n,))]
                pos += ct.itemsize + n * it.itemsize
            else:
                dt = np.dtype(order + _PLY_TYPES[typ])
                fields.append((p, dt))
                pos += dt.itemsize
        dtype = np.dtype(fields)
        rec = np.frombuffer(data, dtype, count, offset)
        for p, typ in plist:
            if isinstance(typ, tuple) and count and np.any(rec[f"{p}__n"] != rec[f"{p}__n"][0]):
                return None
        if name in wanted:
            out[name] = {p: rec[p] for p, _ in plist}
        offset += dtype.itemsize * count
    return out


def read_mesh_file(path: str | os.PathLike, *, with_uv: bool = True, face_memo: dict | None = None) -> MeshFile:
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".obj":
        return read_obj(path, with_uv=with_uv, face_memo=face_memo)
    if suffix == ".ply":
        return read_ply(path)
    raise InputError(f"{path}: unsupported mesh format {suffix!r} (use .obj or .ply)")


def list_mesh_files(folder: str | os.PathLike) -> list[Path]:
    """OBJ or PLY files of ``folder`` in natural order of their names (frame 2 before frame 10)."""
    folder = Path(folder)
    if not folder.exists():
        raise InputError(f"mesh folder not found: {folder}")
    if not folder.is_dir():
        raise InputError(f"{folder} is not a folder of mesh files")
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in MESH_SUFFIXES
             and not p.name.startswith(".")]
    if not files:
        raise InputError(f"no .obj or .ply files in {folder}")
    kinds = {p.suffix.lower() for p in files}
    if len(kinds) > 1:
        raise InputError(f"{folder} mixes .obj and .ply files; convert one format at a time")
    return sorted(files, key=lambda p: natural_key(p.name))


def read_mesh_sequence(folder: str | os.PathLike, *, triangulate: bool = True
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, list[Path]]:
    """Read a folder of per-frame meshes of one topology.

    Returns:
        points (F, V, 3) float32 in file units, faces (T, 3) int32, uv of the first frame or None,
        and the files in frame order.
    Raises:
        InputError naming the file for differing vertex counts or faces, NaN/Inf, corrupt files,
        and polygons when ``triangulate`` is False.
    """
    files = list_mesh_files(folder)
    memo: dict = {}
    first = read_mesh_file(files[0], face_memo=memo)
    if first.triangulated:
        if not triangulate:
            raise InputError(f"{files[0]}: {first.triangulated} faces are not triangles "
                             f"(liplab needs triangle meshes; allow triangulation or triangulate first)")
        warn(f"{folder}: {first.triangulated} polygons per mesh were fan-triangulated")
    V = len(first.points)
    points = np.empty((len(files), V, 3), dtype=np.float32)
    for i, path in enumerate(progress(files, desc="read meshes", unit="mesh")):
        m = first if i == 0 else read_mesh_file(path, with_uv=False, face_memo=memo)
        if len(m.points) != V:
            raise InputError(f"{path} has {len(m.points)} vertices but {files[0].name} has {V}; "
                             f"all frames must share one topology")
        if m.faces is not first.faces and (m.faces.shape != first.faces.shape
                                           or not np.array_equal(m.faces, first.faces)):
            raise InputError(f"{path} has different faces than {files[0].name}; all frames must share one topology")
        if not np.isfinite(m.points).all():
            raise InputError(f"{path} has NaN or Inf vertex coordinates")
        points[i] = m.points
    return points, first.faces, first.uv, files


def corner_uv(uv, faces: np.ndarray) -> np.ndarray | None:
    """Texture coordinates as per-corner (T, 3, 2), from (V, 2) per vertex or (T, 3, 2) per corner."""
    if uv is None:
        return None
    uv = np.asarray(uv, dtype=np.float32)
    faces = np.asarray(faces)
    if uv.ndim == 2 and uv.shape[1] == 2:
        return uv[faces]
    if uv.shape == (len(faces), 3, 2):
        return uv
    raise InputError(f"uv must be (V, 2) or (T, 3, 2), got {uv.shape}")


def vertex_uv(uv_corner: np.ndarray, faces: np.ndarray, n_vertices: int) -> np.ndarray | None:
    """(V, 2) per-vertex texture coordinates when every corner of a vertex has the same ones (no seam),
    else None (the UVs stay per corner)."""
    flat_v = np.asarray(faces).reshape(-1)
    flat_uv = uv_corner.reshape(-1, 2)
    out = np.full((n_vertices, 2), np.nan, np.float32)
    out[flat_v] = flat_uv
    if np.isnan(out).any() or not np.array_equal(out[flat_v], flat_uv):
        return None
    return out


def write_obj(path: str | os.PathLike, points: np.ndarray, faces: np.ndarray, *, uv=None, comment: str = "",
              overwrite: bool = True) -> Path:
    """Write one OBJ (9 significant digits: float32 round-trips exactly), atomically.

    ``uv`` (per vertex (V, 2) or per corner (T, 3, 2)) is written as ``vt`` records, one per distinct
    coordinate pair, and ``f v/vt`` faces; vertex order is kept either way.
    """
    from liplab.io_utils import atomic_write_bytes

    buf = io.BytesIO()
    if comment:
        buf.write(f"# {comment}\n".encode())
    np.savetxt(buf, np.asarray(points, dtype=np.float32), fmt="v %.9g %.9g %.9g")
    f1 = np.asarray(faces, dtype=np.int64) + 1
    cuv = corner_uv(uv, faces)
    if cuv is None:
        np.savetxt(buf, f1, fmt="f %d %d %d")
    else:
        table, inverse = np.unique(cuv.reshape(-1, 2), axis=0, return_inverse=True)
        np.savetxt(buf, table, fmt="vt %.9g %.9g")
        t1 = inverse.reshape(-1, 3) + 1
        np.savetxt(buf, np.stack([f1, t1], axis=2).reshape(len(f1), 6), fmt="f %d/%d %d/%d %d/%d")
    return atomic_write_bytes(path, buf.getvalue(), overwrite=overwrite)


def write_ply(path: str | os.PathLike, points: np.ndarray, faces: np.ndarray, *, uv=None, comment: str = "",
              overwrite: bool = True) -> Path:
    """Write one binary little-endian PLY with float32 vertices and int32 triangles, atomically.

    ``uv``: per-vertex ``s t`` properties when every vertex has one coordinate pair (what Blender and
    MeshLab read), else MeshLab's per-face ``texcoord`` list (6 floats per triangle, seams kept).
    """
    from liplab.io_utils import atomic_write_bytes

    pts = np.ascontiguousarray(points, dtype="<f4")
    cuv = corner_uv(uv, faces)
    per_vertex = vertex_uv(cuv, faces, len(pts)) if cuv is not None else None
    vfields = [("p", "<f4", (3,))] + ([("st", "<f4", (2,))] if per_vertex is not None else [])
    verts = np.empty(len(pts), dtype=vfields)
    verts["p"] = pts
    if per_vertex is not None:
        verts["st"] = per_vertex
    ffields = [("n", "u1"), ("idx", "<i4", (3,))]
    if cuv is not None and per_vertex is None:
        ffields += [("m", "u1"), ("tc", "<f4", (6,))]
    tri = np.empty(len(faces), dtype=ffields)
    tri["n"] = 3
    tri["idx"] = faces
    if "tc" in tri.dtype.names:
        tri["m"] = 6
        tri["tc"] = cuv.reshape(-1, 6)
    header = ["ply", "format binary_little_endian 1.0"]
    if comment:
        header.append(f"comment {comment}")
    header += [f"element vertex {len(pts)}", "property float x", "property float y", "property float z"]
    if per_vertex is not None:
        header += ["property float s", "property float t"]
    header += [f"element face {len(tri)}", "property list uchar int vertex_indices"]
    if "tc" in tri.dtype.names:
        header.append("property list uchar float texcoord")
    header.append("end_header")
    data = ("\n".join(header) + "\n").encode() + verts.tobytes() + tri.tobytes()
    return atomic_write_bytes(path, data, overwrite=overwrite)
