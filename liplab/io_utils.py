"""Atomic file writes and small filesystem helpers.

Every file liplab writes goes to a temporary file in the destination folder
first and is renamed over the destination only when complete (``os.replace``
is atomic on POSIX). A crash, Ctrl-C or kill therefore never leaves a
half-written file under the final name, and an existing good file survives a
failed rewrite.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import secrets
import shutil
import tempfile
import threading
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
    if final.is_dir():
        raise InputError(f"{final} is a folder, expected a file name")
    if final.exists() and not overwrite:
        raise InputError(f"{final} already exists (use --overwrite to replace it)")
    tmp_path = None
    try:
        # The name is chosen before the file is created: Ctrl-C / SIGTERM right after the creation then
        # still finds the file to remove (blocking the signals would not do: pthread_sigmask is per thread,
        # and USD's worker threads would take the signal).
        for _ in range(100):
            tmp_path = folder / f".{final.stem}.{secrets.token_hex(4)}.tmp{final.suffix}"
            try:
                os.close(os.open(str(tmp_path), os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
                break
            except FileExistsError:
                continue
        else:  # pragma: no cover
            raise InputError(f"could not create a temporary file in {folder}")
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


def file_identity(path: str | os.PathLike) -> tuple | None:
    """(device, inode, size, mtime, ctime) of the file at ``path``, None when missing: changes with every
    atomic rewrite (a new inode), so it tells whether a file was rewritten since it was read."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)


def fresh_dir(base: str | os.PathLike, taken: set | frozenset = frozenset()) -> Path:
    """``base`` if neither it nor a name in ``taken`` exists, else the first free ``base-2``, ``base-3``...

    New per-frame folders and export sidecars go to a name nothing references yet, so the file that
    references the old ones stays a complete set until it is atomically replaced.
    """
    base = Path(base)
    cand, k = base, 2
    while cand.exists() or cand.is_symlink() or cand.name in taken:
        cand = base.with_name(f"{base.name}-{k}")
        k += 1
    return cand


def check_writable_folder(folder: str | os.PathLike, what: str = "output folder") -> Path:
    """``folder`` if it exists and a file can be created in it, else InputError.

    Tries it (creates and removes a hidden file) instead of trusting permission bits: root ignores
    them, and a read-only mount or a full quota defeats them.
    """
    folder = Path(folder)
    if not folder.exists():
        raise InputError(f"{what} does not exist: {folder}")
    if not folder.is_dir():
        raise InputError(f"{what} {folder} is not a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=".liplab-probe.", suffix=".tmp", dir=folder)
    except OSError as err:
        raise InputError(f"{what} {folder} is not writable ({err.strerror or type(err).__name__})") from None
    os.close(fd)
    with contextlib.suppress(FileNotFoundError):
        os.unlink(probe)
    return folder


def check_output_file(path: str | os.PathLike, *, overwrite: bool, what: str = "output") -> Path:
    """Checks of a file to be written, made before any long work: its folder exists and is writable,
    it is not a folder, and it only exists when ``overwrite``."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{what} {path} is a folder, expected a file name")
    if path.exists() and not overwrite:
        raise InputError(f"{path} already exists (use --overwrite to replace it)")
    check_writable_folder(path.parent if str(path.parent) else Path("."), "output folder")
    return path


# ---------------------------------------------------------------------- locks
# flock() locks belong to an open file description, so a second open + flock of a path this thread already
# holds would wait for itself: held locks are counted per (thread, device, inode) and re-entered instead.
_held: dict[tuple[int, int, int], int] = {}
_held_guard = threading.Lock()


class LockBusy(InputError):
    """A non-blocking lock is held by another process."""


@contextlib.contextmanager
def path_lock(path: str | os.PathLike, *, blocking: bool = True, on_wait=None) -> Iterator[bool]:
    """Exclusive advisory lock (flock) of the file or folder at ``path``; yields False when it does not exist.

    No lock file is created: the lock is taken on the object itself. Files liplab rewrites are replaced
    atomically (a new inode), so after the lock is granted the path is checked to still name the locked
    inode; a waiter that was queued on a replaced file retries on the new one. ``blocking=False``
    raises :class:`LockBusy` instead of waiting; ``on_wait()`` is called once before a wait. Re-entrant
    within one thread.
    """
    try:
        import fcntl
    except ImportError:  # pragma: no cover - non-POSIX
        yield Path(path).exists()
        return
    path = Path(path)
    tid = threading.get_ident()
    while True:
        try:
            fd = os.open(str(path), os.O_RDONLY)
        except FileNotFoundError:
            yield False
            return
        except OSError as err:
            raise InputError(f"cannot lock {path}: {err.strerror or type(err).__name__}") from None
        st = os.fstat(fd)
        key = (tid, st.st_dev, st.st_ino)
        with _held_guard:
            depth = _held.get(key, 0)
            if depth:
                _held[key] = depth + 1
        if depth:
            os.close(fd)
            try:
                yield True
            finally:
                with _held_guard:
                    _held[key] -= 1
            return
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                if not blocking:
                    raise
                if on_wait is not None:
                    on_wait()
                    on_wait = None
                fcntl.flock(fd, fcntl.LOCK_EX)
        except BlockingIOError:
            os.close(fd)
            raise LockBusy(f"{path} is being written by another liplab process") from None
        except BaseException:
            os.close(fd)
            raise
        try:
            now = os.stat(str(path))
            same = (now.st_dev, now.st_ino) == (st.st_dev, st.st_ino)
        except FileNotFoundError:
            same = False
        if not same:  # replaced (or removed) while we waited: lock what the path names now
            os.close(fd)
            continue
        with _held_guard:
            _held[key] = 1
        try:
            yield True
        finally:
            with _held_guard:
                del _held[key]
            os.close(fd)  # releases the lock
        return


def folder_lock(folder: str | os.PathLike):
    """Exclusive advisory lock on ``folder`` (flock on the directory itself: no lock file is left behind).

    Serializes read-modify-write updates of a small layer (dataset.usda, subject.usda) between processes,
    e.g. subjects generated in parallel.
    """
    return path_lock(folder)


def is_locked(path: str | os.PathLike) -> bool:
    """True when another process (or thread) holds :func:`path_lock` on ``path``."""
    try:
        with path_lock(path, blocking=False):
            return False
    except LockBusy:
        return True


# ---------------------------------------------------------------------- multi-file outputs
PLAN = "plan.json"


class UnitWriter:
    """A main file plus sidecar folders beside it, installed as one unit (``liplab export`` with a plate
    or value clips).

    The main file references its sidecars by relative path, so the main file's atomic rename is the
    commit point of the whole set. New sidecars get names the current main file does not use
    (:func:`fresh_dir`); the old ones are deleted only after the commit. After a kill at any moment the
    main file in place references a complete set: the old one or the new one. What a killed writer
    leaves (its hidden staging folder ``.<stem>.<kind>-XXXX``, uncommitted new sidecars or committed-over
    old ones) is recorded in the staging folder's ``plan.json`` and removed by :func:`recover_units`,
    which the next write of the same output runs, and ``liplab validate --fix``.

    Use::

        with UnitWriter(out, "export", overwrite=True) as unit:
            plate = unit.sidecar(f"{out.stem}_plate")   # (staging path to fill, final name)
            ...                                         # build, referencing final names
            unit.commit(write_main, sidecars_to_replace)
    """

    def __init__(self, final: str | os.PathLike, kind: str, *, overwrite: bool):
        self.final = Path(final)
        self.folder = self.final.parent
        self.kind = kind
        self.overwrite = overwrite
        self.dir: Path | None = None
        self._lock = None
        self._names: list[str] = []  # final sidecar names, in order of sidecar()

    # a writer of the same output that is alive holds the flock of its staging folder
    def __enter__(self) -> "UnitWriter":
        with folder_lock(self.folder):  # no recovery may run between mkdtemp and the staging lock
            busy = recover_units(self.folder, self.final.stem, self.kind)
            if busy:
                raise InputError(f"another liplab process is writing {self.final} (staging folder {busy[0].name}); "
                                 f"wait for it to finish")
            self.dir = Path(tempfile.mkdtemp(prefix=f".{self.final.stem}.{self.kind}-", dir=self.folder))
            self._lock = path_lock(self.dir)
            self._lock.__enter__()
        (self.dir / "new").mkdir()
        return self

    def __exit__(self, et, ev, tb) -> None:
        settled = et is None
        try:
            if et is not None and self.dir is not None:
                plan = _read_plan(self.dir)
                # committed iff the temporary main file was renamed away (the test a recovery makes; a flag
                # set after the rename could miss an interrupt landing between the two)
                if plan is not None and not plan.get("corrupt") and not self.tmp.exists():
                    for name in plan["remove"]:
                        _remove(self.folder / name)
                else:
                    _undo(self.dir, self.folder)
                    with contextlib.suppress(FileNotFoundError):
                        self.tmp.unlink()
                settled = True
        finally:
            # a roll-back that did not finish (a second Ctrl-C) keeps the staging folder, and with it the
            # moved-aside old sidecars, for recover_units
            if self.dir is not None and settled:
                shutil.rmtree(self.dir, ignore_errors=True)
            if self._lock is not None:
                self._lock.__exit__(None, None, None)

    @property
    def tmp(self) -> Path:
        """The main file's temporary name beside it, derived from the staging folder (recovery finds it)."""
        token = self.dir.name.rsplit("-", 1)[1]
        return self.folder / f".{self.final.stem}.{token}.tmp{self.final.suffix}"

    def sidecar(self, base: str) -> tuple[Path, str]:
        """(folder to fill in the staging area, final name) of a new sidecar folder named like ``base``.

        The final name is ``base`` unless something of that name exists beside a main file that may
        reference it, then ``base-2``, ``base-3``...
        """
        if self.final.exists():
            name = fresh_dir(self.folder / base, set(self._names)).name
        else:  # nothing references the old folder: the new one takes its name (the old is moved aside)
            name = base
        self._names.append(name)
        return self.dir / "new" / name, name

    def commit(self, write_main, remove: list[str] = ()) -> None:
        """Install the sidecars, write the main file with ``write_main(tmp_path)`` (which may also validate
        it), rename it onto the final name, then delete the folders in ``remove`` (old sidecars)."""
        remove = [n for n in remove if n not in self._names]
        aside = [n for n in self._names if (self.folder / n).exists() or (self.folder / n).is_symlink()]
        if aside and not self.overwrite:
            raise InputError(f"{self.folder / aside[0]} already exists (use --overwrite to replace it)")
        tmp = self.tmp
        os.close(os.open(str(tmp), os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
        # the plan is written once the temporary main file exists: from here on, "temporary file still
        # there" means "not committed" to a recovery
        atomic_write_text(self.dir / PLAN, json.dumps({"tmp": tmp.name, "new": self._names, "aside": aside,
                                                        "remove": remove}))
        (self.dir / "old").mkdir()
        for name in aside:
            os.replace(self.folder / name, self.dir / "old" / name)
        for name in self._names:
            os.replace(self.dir / "new" / name, self.folder / name)
        write_main(tmp)
        if not tmp.exists() or tmp.stat().st_size == 0:
            raise InputError(f"nothing was written for {self.final}")
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, self.final)  # the commit point
        for name in remove:
            _remove(self.folder / name)


def _remove(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            p.unlink()


def _undo(staging: Path, folder: Path) -> None:
    """Roll an uncommitted unit back: remove its installed sidecars, put moved-aside ones back, drop the
    temporary main file. Idempotent, in an order that a kill during it leaves a state the next recovery
    reads correctly."""
    plan = _read_plan(staging)
    if plan is None or plan.get("corrupt"):
        return
    for name in plan["new"]:
        if not (staging / "new" / name).exists():  # it was installed: the final name holds the new copy
            _remove(folder / name)
            (staging / "new" / name).mkdir(parents=True, exist_ok=True)  # marks it undone
    for name in plan["aside"]:
        if (staging / "old" / name).exists():
            os.replace(staging / "old" / name, folder / name)
    # plan first: a plan without its temporary file would read as committed
    with contextlib.suppress(FileNotFoundError):
        (staging / PLAN).unlink()
    if plan["tmp"]:
        with contextlib.suppress(FileNotFoundError):
            (folder / plan["tmp"]).unlink()


def _read_plan(staging: Path) -> dict | None:
    try:
        plan = json.loads((staging / PLAN).read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError):
        return {"tmp": "", "new": [], "aside": [], "remove": [], "corrupt": True}
    ok = isinstance(plan, dict) and all(isinstance(plan.get(k), list) for k in ("new", "aside", "remove"))
    if not ok or not isinstance(plan.get("tmp"), str):
        return {"tmp": "", "new": [], "aside": [], "remove": [], "corrupt": True}
    # names only: a plan never makes recovery touch anything outside its folder
    safe = re.compile(r"^[^/\\]+$")
    for k in ("new", "aside", "remove"):
        plan[k] = [n for n in plan[k] if isinstance(n, str) and safe.match(n) and n not in (".", "..")]
    if not safe.match(plan["tmp"] or "x"):
        plan["tmp"] = ""
    return plan


def staging_folders(folder: str | os.PathLike, stem: str | None = None, kind: str = "export") -> list[Path]:
    """Hidden staging folders ``.<stem>.<kind>-XXXX`` of :class:`UnitWriter` in ``folder`` (any stem if None)."""
    folder = Path(folder)
    pat = re.compile(rf"^\.{re.escape(stem) if stem is not None else '.+'}\.{re.escape(kind)}-[A-Za-z0-9_]+$")
    try:
        return sorted(p for p in folder.iterdir() if pat.match(p.name) and p.is_dir() and not p.is_symlink())
    except OSError:
        return []


def recover_units(folder: str | os.PathLike, stem: str | None = None, kind: str = "export") -> list[Path]:
    """Finish what killed :class:`UnitWriter` runs left in ``folder``; return the staging folders of live
    writers (left alone).

    Uncommitted (the temporary main file still exists): the new sidecars are removed and moved-aside old
    ones put back. Committed: the old sidecars the new main file replaced are removed. Then the staging
    folder goes.
    """
    folder = Path(folder)
    busy = []
    for staging in staging_folders(folder, stem, kind):
        try:
            with path_lock(staging, blocking=False) as exists:
                if not exists:
                    continue
                recover_one(staging)
        except LockBusy:
            busy.append(staging)
    return busy


def recover_one(staging: Path) -> None:
    """Recovery of one stale staging folder (its writer is dead; see :func:`recover_units`)."""
    folder = staging.parent
    plan = _read_plan(staging)
    if plan is None:  # killed before installing anything: only the staging folder and the temporary main file
        token = staging.name.rsplit("-", 1)[1]
        stem = staging.name[1:].rsplit(".", 1)[0]
        for p in folder.glob(f".{glob_escape(stem)}.{token}.tmp*"):
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
    elif plan.get("corrupt"):
        return  # cannot tell what it holds: left for a person (validate reports it)
    elif plan["tmp"] and (folder / plan["tmp"]).exists():
        _undo(staging, folder)
    else:
        for name in plan["remove"]:
            _remove(folder / name)
    shutil.rmtree(staging, ignore_errors=True)


def glob_escape(text: str) -> str:
    import glob

    return glob.escape(text)
