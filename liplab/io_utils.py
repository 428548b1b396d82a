"""Atomic file writes and small filesystem helpers.

Every file liplab writes goes to a temporary file in the destination folder
first and is renamed over the destination only when complete (``os.replace``
is atomic on POSIX). A crash, Ctrl-C or kill therefore never leaves a
half-written file under the final name, and an existing good file survives a
failed rewrite.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator

from liplab.errors import InputError


@contextlib.contextmanager
def atomic_path(final: str | os.PathLike, *, overwrite: bool = True) -> Iterator[Path]:
    """Yield a temporary path beside ``final``; rename it onto ``final`` on success.

    The temporary name keeps the suffix of ``final`` (USD, EXR and OpenCV pick
    the file format from the extension). On any exception the temporary file
    is removed and ``final`` is left as it was.
    """
    final = Path(final)
    folder = final.parent
    if not folder.is_dir():
        raise InputError(f"output folder does not exist: {folder}")
    if not os.access(folder, os.W_OK):
        raise InputError(f"output folder is not writable: {folder}")
    if final.exists() and not overwrite:
        raise InputError(f"{final} already exists (use --overwrite to replace it)")
    tmp_path = None
    try:
        # Ctrl-C / SIGTERM between mkstemp and the assignment would leak the temporary file: hold the
        # signals back for those few instructions (a pending signal is raised right after, inside this try).
        with _signals_deferred():
            fd, tmp = tempfile.mkstemp(prefix=f".{final.stem}.", suffix=f".tmp{final.suffix}", dir=folder)
            tmp_path = Path(tmp)
            os.close(fd)
        yield tmp_path
        if not tmp_path.exists() or tmp_path.stat().st_size == 0:
            raise InputError(f"nothing was written for {final}")
        # mkstemp creates 0600 files; give the result the mode a plain open() would (0666 & ~umask).
        os.chmod(tmp_path, 0o666 & ~_umask())
        os.replace(tmp_path, final)
    except BaseException:
        if tmp_path is not None:
            with contextlib.suppress(FileNotFoundError):
                tmp_path.unlink()
        raise


@contextlib.contextmanager
def _signals_deferred():
    import signal

    sigs = {signal.SIGINT, signal.SIGTERM}
    if not hasattr(signal, "pthread_sigmask"):  # pragma: no cover - non-POSIX
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, sigs)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(final: str | os.PathLike, data: bytes, *, overwrite: bool = True) -> Path:
    """Write ``data`` to ``final`` atomically; return the final path."""
    with atomic_path(final, overwrite=overwrite) as tmp:
        tmp.write_bytes(data)
    return Path(final)


def atomic_write_text(final: str | os.PathLike, text: str, *, overwrite: bool = True) -> Path:
    """Write ``text`` (UTF-8) to ``final`` atomically; return the final path."""
    return atomic_write_bytes(final, text.encode("utf-8"), overwrite=overwrite)


def is_inside(path: str | os.PathLike, root: str | os.PathLike) -> bool:
    """True when ``path`` resolves (symlinks followed) to a location inside ``root``."""
    try:
        Path(path).resolve().relative_to(Path(root).resolve())
        return True
    except ValueError:
        return False
