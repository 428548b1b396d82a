"""Model files: one ``.npz`` holding named arrays plus JSON metadata — never pickle.

The metadata travels inside the archive as a 0-d unicode array under the
reserved key ``__meta__`` (a JSON object), so the whole file loads with
``np.load(..., allow_pickle=False)`` and one file is one model. Writes are
atomic (:func:`liplab.io_utils.atomic_path`): an existing model is never
half-overwritten.

Every file records ``format`` (``"liplab-model"``), ``format_version``
(:data:`FORMAT_VERSION`) and the ``liplab_version`` that wrote it. Loading
refuses another format version. The liplab version is informative only
(a model stays loadable across releases as long as the format is unchanged);
pass it in ``expect`` to require an exact match. Everything else that must
agree between a model and the data it is applied to — tracker topology hash,
feature set, mask — is checked with ``expect``.
"""

from __future__ import annotations

import json
import os
import zipfile
import zlib
from pathlib import Path

import numpy as np

from liplab.errors import InputError
from liplab.io_utils import atomic_path

__all__ = ["save_model", "load_model", "FORMAT", "FORMAT_VERSION", "META_KEY"]

FORMAT = "liplab-model"
FORMAT_VERSION = 1
META_KEY = "__meta__"
_RESERVED = ("format", "format_version", "liplab_version")


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray) and obj.size <= 10_000:
        return obj.tolist()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    raise TypeError(f"model metadata value of type {type(obj).__name__} is not JSON-serializable "
                    f"(store arrays in `arrays`, not in `meta`)")


def save_model(path, arrays: dict[str, np.ndarray], meta: dict, *, overwrite: bool = False) -> Path:
    """Write ``arrays`` and JSON ``meta`` to the ``.npz`` file ``path`` atomically; return the path.

    ``meta`` must be JSON-serializable (numpy scalars are converted); the
    format keys (``format``, ``format_version``, ``liplab_version``) are added
    here. Refuses to replace an existing file unless ``overwrite``.
    """
    from liplab import __version__

    path = Path(path)
    if META_KEY in arrays:
        raise InputError(f"array name '{META_KEY}' is reserved for the model metadata")
    clean = {}
    for name, value in arrays.items():
        if not isinstance(name, str) or not name:
            raise InputError(f"model array names must be non-empty strings, got {name!r}")
        value = np.asarray(value)
        if value.dtype.hasobject:
            raise InputError(f"model array '{name}' has dtype object; only numeric and string arrays are stored")
        clean[name] = value
    full_meta = {**dict(meta), "format": FORMAT, "format_version": FORMAT_VERSION, "liplab_version": __version__}
    try:
        text = json.dumps(full_meta, default=_json_default, sort_keys=True, allow_nan=False)
    except ValueError as err:
        raise InputError(f"model metadata for {path} is not valid JSON ({err})") from None
    clean[META_KEY] = np.array(text)
    with atomic_path(path, overwrite=overwrite) as tmp:
        # Through a file handle: np.savez would otherwise append ".npz" to a name without it.
        with open(tmp, "wb") as fh:
            np.savez(fh, **clean)
    return path


def load_model(path, *, expect: dict | None = None) -> tuple[dict[str, np.ndarray], dict]:
    """Read a model file written by :func:`save_model`; return ``(arrays, meta)``.

    InputError (one line) when the file is missing or unreadable, is not a
    liplab model, has another format version, or when a metadata key differs
    from ``expect`` (e.g. ``{"topology_hash": ..., "feature_set": "combined"}``);
    the message names the key and both values.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"model file not found: {path}")
    try:
        z = np.load(path, allow_pickle=False)
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise InputError(f"{path} is a single .npy array, not a liplab model (.npz)")
        with z:
            arrays = {name: z[name] for name in z.files}
    except InputError:
        raise
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as err:
        # ValueError also covers object arrays, which allow_pickle=False refuses to load.
        raise InputError(f"{path} is not a readable liplab model file ({type(err).__name__}: {err})") from None
    if META_KEY not in arrays:
        raise InputError(f"{path} has no liplab model metadata (not written by liplab?)")
    raw = arrays.pop(META_KEY)
    try:
        meta = json.loads(str(raw[()]))
    except (ValueError, IndexError, TypeError) as err:
        raise InputError(f"{path} has corrupt model metadata ({err})") from None
    if not isinstance(meta, dict):
        raise InputError(f"{path} has corrupt model metadata (not a JSON object)")
    if meta.get("format") != FORMAT:
        raise InputError(f"{path} is not a liplab model file (format {meta.get('format')!r})")
    if meta.get("format_version") != FORMAT_VERSION:
        raise InputError(f"{path} has model format version {meta.get('format_version')!r} but this liplab reads "
                         f"version {FORMAT_VERSION} (retrain the model with this version)")
    for key, want in (expect or {}).items():
        # compare in JSON form: tuples become lists, numpy scalars plain numbers, as when saved
        want_j = json.loads(json.dumps(want, default=_json_default))
        if key not in meta:
            raise InputError(f"{path}: model has no '{key}' but {want_j!r} is expected")
        if meta[key] != want_j:
            raise InputError(f"{path}: model {key} is {_short(meta[key])} but {_short(want_j)} is expected")
    return arrays, meta


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."
