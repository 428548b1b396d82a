"""Values on the prims of liplab's USD layers, shared by takes, subjects and datasets: static attribute values
(JSON values and numeric arrays with their exact dtype and shape), triangle faces and UVs of meshes, asset
paths confined to the dataset root.

The layer modules build on this one (:mod:`liplab.dataset.take`, :mod:`liplab.dataset.subject`,
:mod:`liplab.dataset.dataset`); it imports none of them.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from pxr import Sdf, Usd, UsdGeom, Vt

from liplab.dataset import _vt
from liplab.errors import InputError
from liplab.io_utils import is_inside

__all__ = ["resolve_asset", "check_faces", "topology_problem", "write_uv", "write_static", "read_static"]


def resolve_asset(path_str: str, relative_to: Path, root: Path) -> Path:
    """Absolute path of an asset path authored relative to ``relative_to``; InputError outside ``root``."""
    p = Path(path_str)
    full = (p if p.is_absolute() else Path(relative_to) / p).resolve()
    if not is_inside(full, root):
        raise InputError(f"asset path {path_str!r} escapes the dataset root {root}")
    return full


def check_faces(faces, V: int, what: str, *, manifold: bool = False) -> np.ndarray:
    """(T, 3) int32 faces, checked against ``V`` vertices (and with ``manifold``, that they are proper,
    distinct triangles with no edge shared by more than two: imported capture data must be)."""
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.shape[0] == 0:
        raise InputError(f"{what}: faces must have shape (T, 3) (triangles), got {faces.shape}")
    if not np.issubdtype(faces.dtype, np.integer):
        if not (np.issubdtype(faces.dtype, np.floating) and np.all(faces == np.round(faces))):
            raise InputError(f"{what}: faces must be integer vertex indices")
    if faces.min() < 0 or faces.max() >= V:
        raise InputError(f"{what}: face indices must be in 0..{V - 1}, got {faces.min()}..{faces.max()}")
    faces = np.ascontiguousarray(faces, dtype=np.int32)
    if manifold:
        problem = topology_problem(faces)
        if problem:
            raise InputError(f"{what}: {problem}")
    return faces


def topology_problem(faces: np.ndarray) -> str | None:
    """Why (T, 3) triangles are not a usable mesh, or None: a triangle repeating a vertex, the same
    triangle twice, or an edge shared by more than two triangles (non-manifold). The gradient-domain
    correction and Poisson reconstruction need a manifold mesh of proper triangles."""
    faces = np.asarray(faces, dtype=np.int64)
    rep = np.flatnonzero((faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2]))
    if rep.size:
        t = int(rep[0])
        return (f"{rep.size} degenerate triangle(s) repeat a vertex (first: triangle {t}, "
                f"vertices {faces[t].tolist()})")
    key = np.sort(faces, axis=1)
    _, first, count = np.unique(key, axis=0, return_index=True, return_counts=True)
    if (count > 1).any():
        t = int(first[count > 1][0])
        return f"{int((count > 1).sum())} triangle(s) appear more than once (first: vertices {faces[t].tolist()})"
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    uniq, count = np.unique(edges, axis=0, return_counts=True)
    if (count > 2).any():
        e = uniq[count > 2][0]
        return (f"{int((count > 2).sum())} non-manifold edge(s) shared by more than two triangles "
                f"(first: vertices {int(e[0])}-{int(e[1])}, {int(count[count > 2][0])} triangles)")
    return None


def write_uv(mesh: UsdGeom.Mesh, uv, V: int, T: int, what: str) -> None:
    """Author ``uv`` ((V, 2) per vertex, or (T, 3, 2) per face corner) as the mesh's ``primvars:st``."""
    uv = np.asarray(uv, dtype=np.float32)
    if uv.shape == (V, 2):
        interp = UsdGeom.Tokens.vertex
    elif uv.shape in ((T, 3, 2), (3 * T, 2)):
        interp = UsdGeom.Tokens.faceVarying
        uv = uv.reshape(-1, 2)
    else:
        raise InputError(f"{what}: uv must be (V, 2) or (T, 3, 2), got {uv.shape}")
    if not np.isfinite(uv).all():
        raise InputError(f"{what}: uv has NaN or Inf values")
    pv = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, interp)
    pv.Set(Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(uv)))


def write_static(usd_prim: Usd.Prim, aname: str, value, what: str) -> None:
    """Author a static value: str, bool, int, float, dict/list (as JSON), numpy array or scalar."""
    if usd_prim.HasProperty(aname):
        usd_prim.RemoveProperty(aname)
    if isinstance(value, (np.ndarray, np.generic)):
        arr = np.asarray(value)
        if np.issubdtype(arr.dtype, np.str_):
            attr = usd_prim.CreateAttribute(aname, Sdf.ValueTypeNames.StringArray)
            attr.Set(Vt.StringArray([str(s) for s in arr.reshape(-1)]))
            attr.SetCustomDataByKey(_vt.SHAPE_KEY, json.dumps(list(arr.shape)))
            return
        type_name, vt_cls, store = _vt.storage_for(arr.dtype, what)
        attr = usd_prim.CreateAttribute(aname, type_name)
        attr.Set(_vt.to_vt(arr, vt_cls, store))
        _vt.tag(attr, arr.dtype, arr.shape)
    elif isinstance(value, str):
        usd_prim.CreateAttribute(aname, Sdf.ValueTypeNames.String).Set(value)
    elif isinstance(value, bool):
        usd_prim.CreateAttribute(aname, Sdf.ValueTypeNames.Bool).Set(value)
    elif isinstance(value, int):
        usd_prim.CreateAttribute(aname, Sdf.ValueTypeNames.Int64).Set(value)
    elif isinstance(value, float):
        usd_prim.CreateAttribute(aname, Sdf.ValueTypeNames.Double).Set(value)
    elif isinstance(value, (dict, list, tuple)):
        try:
            text = json.dumps(value, sort_keys=True)
        except (TypeError, ValueError) as err:
            raise InputError(f"{what}: value is not JSON-serializable ({err})") from None
        attr = usd_prim.CreateAttribute(aname, Sdf.ValueTypeNames.String)
        attr.Set(text)
        attr.SetCustomDataByKey(_vt.JSON_KEY, True)
    else:
        raise InputError(f"{what}: cannot store a value of type {type(value).__name__}")


def read_static(attr: Usd.Attribute):
    """The value :func:`write_static` authored on ``attr`` (arrays with their exact dtype and shape)."""
    value = attr.Get()
    if attr.GetCustomDataByKey(_vt.JSON_KEY):
        return json.loads(value)
    dtype, shape = _vt.read_tag(attr)
    tn = attr.GetTypeName()
    if tn == Sdf.ValueTypeNames.StringArray:
        arr = np.array([str(s) for s in value])
        return arr.reshape(shape) if shape is not None else [str(s) for s in value]
    if dtype is not None:
        return _vt.from_vt(value, dtype, shape)
    if isinstance(value, (str, bool, int, float)):
        return value
    try:
        return np.asarray(value)
    except Exception:  # noqa: BLE001 - foreign types come back as USD values
        return value
