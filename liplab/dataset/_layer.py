"""Opening and saving USD layers safely (fresh reads, atomic writes).

Layers are opened with ``Sdf.Layer.OpenAsAnonymous``: that bypasses Sdf's
layer registry, so a file replaced on disk (by another process, or by an
earlier ``save`` in this one) is always read fresh instead of coming back
stale from the cache. Layers are written with ``layer.Export`` to a temporary
file in the destination folder and renamed over the destination
(:func:`liplab.io_utils.atomic_path`), so a crash or Ctrl-C never leaves a
half-written layer under the final name.
"""

from __future__ import annotations

import re
from pathlib import Path

from pxr import Sdf, Tf, Usd, UsdGeom

from liplab.errors import InputError
from liplab.io_utils import atomic_path, folder_lock, path_lock  # noqa: F401 - re-exported

METERS_PER_UNIT = 0.01  # centimetres
UP_AXIS = "Y"

_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_FILE_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")


def check_identifier(name: str, what: str) -> str:
    """``name`` if it is a valid USD prim/property identifier, else InputError."""
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise InputError(f"{what} {name!r} is not a valid name (letters, digits and _, not starting with a digit)")
    return name


def check_file_name(name: str, what: str) -> str:
    """``name`` if it is usable as a subject/take file or folder name, else InputError."""
    if not isinstance(name, str) or not _FILE_NAME_RE.match(name) or name in (".", ".."):
        raise InputError(f"{what} {name!r} is not a valid name (letters, digits, '_', '-', '.')")
    return name


def check_take_name(name: str) -> str:
    """A take name (the file is ``<name>.usdc``): a file name without a USD extension."""
    check_file_name(name, "take name")
    stem, dot, ext = name.rpartition(".")
    if dot and ext.lower() in ("usdc", "usda", "usd", "usdz"):
        raise InputError(f"take name {name!r} must not include the file extension (use {stem!r}: the file is "
                         f"{stem}.usdc)")
    return name


def open_layer(path: str | Path, what: str = "USD file") -> Sdf.Layer:
    """Read ``path`` into a fresh anonymous layer; InputError if missing or unreadable."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{what} not found: {path}")
    if path.stat().st_size == 0:
        raise InputError(f"{what} is empty: {path}")
    try:
        layer = Sdf.Layer.OpenAsAnonymous(str(path))
    except Tf.ErrorException as err:
        raise InputError(f"{what} {path} is corrupt or not a USD layer ({usd_error_text(err, path)})") from None
    if layer is None:
        raise InputError(f"{what} {path} is corrupt or not a USD layer")
    return layer


def usd_error_text(err: Exception, path: str | Path | None = None) -> str:
    """The message of a ``Tf.ErrorException`` without USD's C++ location wrapper, on one line.

    Tf formats errors as ``Error in 'func' at line N in file F : 'message'``: the message is what a user
    can act on (e.g. ``dataset.usda:6:3: Expected } ...``).
    """
    text = " ".join(str(err).split())
    msgs = re.findall(r"in file \S+ : '(.*?)'(?= Error in |$)", text)
    msg = (msgs[0] if msgs else text).strip()
    if path is not None:
        msg = msg.replace(str(path), Path(path).name)
    return (msg or "unreadable")[:200]


def open_stage(layer: Sdf.Layer) -> Usd.Stage:
    """A stage over ``layer`` alone (edits go to ``layer``)."""
    return Usd.Stage.Open(layer, Usd.Stage.LoadAll)


def write_layer(layer: Sdf.Layer, path: str | Path, *, name: str | Path | None = None) -> Path:
    """Write ``layer`` to ``path`` as it is (format from the suffix: .usda text, .usdc crate); USD's errors
    become a one-line InputError naming ``name`` (default: ``path``).

    Not atomic by itself: for a path nobody reads until it is renamed (the temporary file of
    :func:`export_layer` or of a :class:`liplab.io_utils.UnitWriter`, a file in a staging folder).
    """
    path = Path(path)
    try:
        ok = layer.Export(str(path))
    except Tf.ErrorException as err:
        raise InputError(f"could not write {name or path}: {' '.join(str(err).split())[:200]}") from None
    if not ok:
        raise InputError(f"could not write {name or path}")
    return path


def export_layer(layer: Sdf.Layer, final: str | Path, *, overwrite: bool = True) -> Path:
    """Write ``layer`` to ``final`` atomically (format from the suffix: .usda text, .usdc crate)."""
    final = Path(final)
    with atomic_path(final, overwrite=overwrite) as tmp:
        write_layer(layer, tmp, name=final)
    return final


def author_stage_metadata(stage: Usd.Stage, default_prim: str, *, fps: float | None = None,
                          start: float | None = None, end: float | None = None) -> None:
    """cm units, Y up, default prim and (for takes) fps and frame range."""
    UsdGeom.SetStageMetersPerUnit(stage, METERS_PER_UNIT)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    prim = stage.GetPrimAtPath("/" + default_prim)
    if prim:
        stage.SetDefaultPrim(prim)
    if fps is not None:
        stage.SetTimeCodesPerSecond(float(fps))
        stage.SetFramesPerSecond(float(fps))
    if start is not None:
        stage.SetStartTimeCode(float(start))
    if end is not None:
        stage.SetEndTimeCode(float(end))


class CachedLayer:
    """A layer file read fresh whenever it changed on disk (keyed on inode, size and mtime), saved atomically
    (:func:`export_layer`): the dataset and subject layers."""

    def __init__(self, path: Path, what: str):
        self.path = path
        self.what = what
        self._layer = None
        self._key = None

    def _stat_key(self):
        st = self.path.stat()
        return (st.st_ino, st.st_size, st.st_mtime_ns)

    def get(self) -> Sdf.Layer:
        key = self._stat_key() if self.path.exists() else None
        if self._layer is None or key != self._key:
            self._layer = open_layer(self.path, self.what)
            self._key = key
        return self._layer

    def save(self, layer: Sdf.Layer) -> None:
        try:
            export_layer(layer, self.path, overwrite=True)
        except BaseException:
            self._layer = None
            raise
        self._layer = layer
        self._key = self._stat_key()

    def invalidate(self) -> None:
        self._layer = None
