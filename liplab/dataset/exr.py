"""Float32 multi-channel EXR maps (contour likelihoods "inner"/"outer") with header metadata.

Written and read through the ``OpenEXR`` package (``OpenEXR.File``); OpenCV
5.x wheels have no EXR codec. Channels are float32 (float64 is rejected rather
than silently rounded). Header values round-trip exactly: an EXR ``float``
attribute is 32-bit and its ``int`` is 32-bit, so a float that float32 cannot
hold exactly, or an int outside int32, is stored as a string and restored from
the type map kept in the ``liplabTypes`` attribute.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from liplab.errors import InputError
from liplab.io_utils import atomic_path

_TYPES_KEY = "liplabTypes"
# Attributes every EXR file has; they are not user metadata.
_STANDARD = {"channels", "compression", "dataWindow", "displayWindow", "lineOrder", "pixelAspectRatio",
             "screenWindowCenter", "screenWindowWidth", "type", "version", "chunkCount", "tiles", "name",
             "view", "multiView", _TYPES_KEY}


def write_exr(path: str | os.PathLike, channels: dict[str, np.ndarray], header: dict | None = None, *,
              overwrite: bool = True) -> Path:
    """Write ``channels`` (name -> (H, W) float32) with ``header`` (str -> str | int | float) atomically."""
    import OpenEXR

    path = Path(path)
    if not channels:
        raise InputError(f"{path}: no channels to write")
    shape = None
    pixels = {}
    for name, arr in channels.items():
        arr = np.asarray(arr)
        if arr.dtype == np.float64:
            raise InputError(f"{path}: channel {name!r} is float64; EXR maps are float32 (convert explicitly)")
        if arr.dtype != np.float32:
            raise InputError(f"{path}: channel {name!r} has dtype {arr.dtype}; EXR maps are float32")
        if arr.ndim != 2 or arr.size == 0:
            raise InputError(f"{path}: channel {name!r} must be a non-empty (H, W) array, got {arr.shape}")
        if shape is not None and arr.shape != shape:
            raise InputError(f"{path}: channel {name!r} is {arr.shape}, other channels are {shape}")
        shape = arr.shape
        pixels[str(name)] = np.ascontiguousarray(arr)
    hdr = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    types = {}
    for key, value in (header or {}).items():
        key = str(key)
        if key in _STANDARD:
            raise InputError(f"{path}: header key {key!r} is reserved by EXR")
        if isinstance(value, bool):
            hdr[key], types[key] = str(int(value)), "bool"
        elif isinstance(value, (int, np.integer)):
            value = int(value)
            if -2**31 <= value < 2**31:
                hdr[key], types[key] = value, "int"
            else:
                hdr[key], types[key] = str(value), "int:str"
        elif isinstance(value, (float, np.floating)):
            value = float(value)
            if np.isfinite(value) and float(np.float32(value)) == value:
                hdr[key], types[key] = value, "float"
            else:
                hdr[key], types[key] = repr(value), "float:str"
        elif isinstance(value, str):
            hdr[key], types[key] = value, "str"
        else:
            raise InputError(f"{path}: header value {key!r} must be str, int or float, "
                             f"got {type(value).__name__}")
    hdr[_TYPES_KEY] = json.dumps(types, sort_keys=True)
    with atomic_path(path, overwrite=overwrite) as tmp:
        try:
            with OpenEXR.File(hdr, pixels) as f:
                f.write(str(tmp))
        except Exception as err:  # noqa: BLE001 - OpenEXR raises plain exceptions
            raise InputError(f"could not write EXR {path}: {' '.join(str(err).split())[:160]}") from None
    return path


def read_exr(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict]:
    """(channels name -> (H, W) float32, header metadata) of an EXR file written by :func:`write_exr`
    (other EXR files work too: their non-standard attributes are returned as the header)."""
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise InputError(f"EXR file not found: {path}")
    try:
        with OpenEXR.File(str(path)) as f:
            raw = dict(f.header())  # copy: the live header is cleared when the file closes
            chans = {name: np.array(ch.pixels) for name, ch in f.channels().items()}
    except Exception as err:  # noqa: BLE001
        raise InputError(f"EXR file {path} is corrupt or unreadable ({' '.join(str(err).split())[:160]})") from None
    channels = {}
    for name, px in chans.items():
        if px.ndim == 3:  # OpenEXR groups R,G,B(,A) into one (H, W, C) array; split them back
            for i, sub in enumerate(name.split(",") if "," in name else [f"{name}{j}" for j in range(px.shape[2])]):
                channels[sub] = np.ascontiguousarray(px[..., i], dtype=np.float32)
        else:
            if px.dtype != np.float32:
                px = px.astype(np.float32)
            channels[name] = px
    types = {}
    if _TYPES_KEY in raw:
        try:
            types = json.loads(raw[_TYPES_KEY])
        except (TypeError, ValueError):
            raise InputError(f"EXR file {path} has a corrupt {_TYPES_KEY} attribute") from None
    header = {}
    keys = types.keys() if types else [k for k in raw if k not in _STANDARD]
    for key in keys:
        if key not in raw:
            raise InputError(f"EXR file {path}: header key {key!r} is missing")
        value, kind = raw[key], types.get(key)
        if kind == "bool":
            value = bool(int(value))
        elif kind in ("int", "int:str"):
            value = int(value)
        elif kind in ("float", "float:str"):
            value = float(value)
        elif kind == "str":
            value = str(value)
        header[key] = value
    return channels, header
