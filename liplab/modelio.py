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
# What a model of a given ``kind`` needs to be usable: checked on load, so a damaged or hand-edited file is
# refused in one line naming what is missing instead of failing deep inside the stage that uses it.
# (liplab.correction.CorrectionModel.save writes these; the regressor's own arrays, prefix ``reg_``, are
# checked by liplab.regress when it reads them.)
REQUIRED = {
    "liplab-correction": {
        "meta": {"regressor": ("rbf", "affine"), "feature_set": None, "rotation_compensation": None,
                 "prototype_stride": None, "pca_keep": None, "reach_iod": None, "params": None,
                 "topology_hash": None, "n_train": None, "train_groups": None},
        "arrays": ("face_mask", "fx_pca_vertices", "fx_pca_components", "fx_pca_energy", "fx_on", "fx_out",
                   "fx_normal"),
        "arrays_if": {("regressor", "affine"): ("ood_prototypes",)},
    },
}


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
    arrays = read_npz(path, "liplab model file")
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
    _check_required(path, arrays, meta)
    for key, want in (expect or {}).items():
        # compare in JSON form: tuples become lists, numpy scalars plain numbers, as when saved
        want_j = json.loads(json.dumps(want, default=_json_default))
        if key not in meta:
            raise InputError(f"{path}: model has no '{key}' but {want_j!r} is expected")
        if meta[key] != want_j:
            raise InputError(f"{path}: model {key} is {_short(meta[key])} but {_short(want_j)} is expected")
    return arrays, meta


def _check_required(path: Path, arrays: dict, meta: dict) -> None:
    spec = REQUIRED.get(meta.get("kind"))
    if spec is None:
        return
    for key, allowed in spec["meta"].items():
        if key not in meta:
            raise InputError(f"{path}: model metadata has no '{key}' (damaged or not written by liplab train)")
        if allowed is not None and meta[key] not in allowed:
            raise InputError(f"{path}: model {key} is {_short(meta[key])}; expected one of {', '.join(allowed)}")
    need = list(spec["arrays"])
    for (key, value), extra in spec.get("arrays_if", {}).items():
        if meta.get(key) == value:
            need += extra
    missing = [a for a in need if a not in arrays]
    if missing:
        raise InputError(f"{path}: model has no array(s) {', '.join(missing)} (damaged or not written by "
                         f"liplab train)")
    for name in need:
        a = arrays[name]
        if a.dtype.kind not in "biuf" or (a.dtype.kind == "f" and not np.isfinite(a).all()):
            raise InputError(f"{path}: model array '{name}' must be finite numbers (got dtype {a.dtype})")
    if arrays["face_mask"].ndim != 1 or arrays["face_mask"].size == 0 if "face_mask" in arrays else False:
        raise InputError(f"{path}: model array 'face_mask' must be a non-empty 1-D mask")


def model_meta(path) -> dict | None:
    """The metadata of a model file without reading its arrays (a cheap look at e.g. its cache key), or
    None when the file is not a readable liplab model (:func:`load_model` says why)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if META_KEY not in z.files:
                return None
            meta = json.loads(str(z[META_KEY][()]))
    except (OSError, ValueError, EOFError, KeyError, IndexError, TypeError, zipfile.BadZipFile, zlib.error):
        return None
    return meta if isinstance(meta, dict) else None


def read_npz(path, what: str = "NPZ file") -> dict[str, np.ndarray]:
    """Every array of the ``.npz`` file ``path``, never unpickling anything; InputError (one line) saying
    what is wrong: missing, empty, a pickle or a single .npy instead of an NPZ, not a zip archive at all,
    truncated or corrupt, or an array of Python objects (which only pickle can load)."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{what} not found: {path}")
    if not path.is_file():
        raise InputError(f"{what} {path} is not a file")
    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
    except OSError as err:
        raise InputError(f"{what} {path} cannot be read ({err.strerror or type(err).__name__})") from None
    if not head:
        raise InputError(f"{what} is empty: {path}")
    if head.startswith(b"\x93NUMPY"):
        raise InputError(f"{what} {path} is a single .npy array, not an .npz archive of named arrays")
    if head[:1] == b"\x80" and head[1:2] in (b"\x02", b"\x03", b"\x04", b"\x05"):
        raise InputError(f"{what} {path} is a Python pickle, which liplab never loads (save the arrays with "
                         f"numpy.savez)")
    if not head.startswith((b"PK\x03\x04", b"PK\x05\x06")):
        raise InputError(f"{what} {path} is not an NPZ file (not a zip archive of .npy arrays)")
    arrays = {}
    try:
        with np.load(path, allow_pickle=False) as z:
            for name in z.files:
                try:
                    arrays[name] = z[name]
                except ValueError as err:
                    if "allow_pickle" in str(err):
                        raise InputError(f"{what} {path}: array '{name}' holds Python objects (pickled data), "
                                         f"which liplab never loads; store numeric arrays") from None
                    raise
    except InputError:
        raise
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error, NotImplementedError) as err:
        msg = " ".join(str(err).split())[:120]
        raise InputError(f"{path} is not a readable {what} (truncated or corrupt; {type(err).__name__}: {msg})") from None
    return arrays


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."
