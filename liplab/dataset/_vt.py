"""numpy <-> USD (Vt / Sdf) conversions for liplab's generic numeric attributes.

Generic arrays are stored as a *flat* typed USD array (``float[]``, ``double[]``,
``int[]`` ...) and the exact numpy dtype and shape are kept in the attribute's
customData (``liplab:dtype``, ``liplab:shape``), so any array round-trips
bit-for-bit while staying readable by other USD tools. Conversion always goes
through ``Vt.*Array.FromNumpy`` (``.tolist()`` is two orders of magnitude slower).
"""

from __future__ import annotations

import json

import numpy as np
from pxr import Sdf, Vt

from liplab.errors import InputError

# numpy dtype -> (USD value type name, Vt array class, storage dtype)
_STORAGE = {
    "float16": ("HalfArray", "HalfArray", "float16"),
    "float32": ("FloatArray", "FloatArray", "float32"),
    "float64": ("DoubleArray", "DoubleArray", "float64"),
    "int8": ("IntArray", "IntArray", "int32"),
    "int16": ("IntArray", "IntArray", "int32"),
    "int32": ("IntArray", "IntArray", "int32"),
    "int64": ("Int64Array", "Int64Array", "int64"),
    "uint8": ("UCharArray", "UCharArray", "uint8"),
    "uint16": ("UIntArray", "UIntArray", "uint32"),
    "uint32": ("UIntArray", "UIntArray", "uint32"),
    "uint64": ("UInt64Array", "UInt64Array", "uint64"),
    "bool": ("BoolArray", "BoolArray", "bool"),
}

DTYPE_KEY = "liplab:dtype"
SHAPE_KEY = "liplab:shape"
JSON_KEY = "liplab:json"


def storage_for(dtype: np.dtype, what: str):
    """(Sdf value type, Vt class, storage numpy dtype) for ``dtype``; InputError if unsupported."""
    key = np.dtype(dtype).name
    if key not in _STORAGE:
        raise InputError(f"{what}: arrays of dtype {key} cannot be stored (use a numeric or bool dtype)")
    type_name, vt_name, store = _STORAGE[key]
    return getattr(Sdf.ValueTypeNames, type_name), getattr(Vt, vt_name), np.dtype(store)


def to_vt(values: np.ndarray, vt_cls, store_dtype) -> object:
    """Flat Vt array holding ``values`` (any shape) converted to ``store_dtype``."""
    flat = np.ascontiguousarray(np.asarray(values).reshape(-1), dtype=store_dtype)
    return vt_cls.FromNumpy(flat)


def tag(attr, dtype: np.dtype, shape: tuple[int, ...]) -> None:
    """Record the numpy dtype and (per-value) shape in the attribute's customData."""
    attr.SetCustomDataByKey(DTYPE_KEY, np.dtype(dtype).name)
    attr.SetCustomDataByKey(SHAPE_KEY, json.dumps([int(s) for s in shape]))


def read_tag(attr) -> tuple[np.dtype | None, tuple[int, ...] | None]:
    dt = attr.GetCustomDataByKey(DTYPE_KEY)
    sh = attr.GetCustomDataByKey(SHAPE_KEY)
    dtype = np.dtype(dt) if dt else None
    shape = tuple(json.loads(sh)) if sh else None
    return dtype, shape


def from_vt(value, dtype: np.dtype | None, shape: tuple[int, ...] | None) -> np.ndarray:
    """numpy array from a stored Vt value, restoring the tagged dtype and shape."""
    arr = np.asarray(value)
    if dtype is not None:
        arr = arr.astype(dtype, copy=False)
    if shape is not None:
        arr = arr.reshape(shape)
    return arr
