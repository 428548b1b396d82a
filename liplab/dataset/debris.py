"""What interrupted writers leave in a dataset, found and removed safely.

A killed liplab process cannot clean up after itself, but it never leaves a half-written file under a
final name (atomic writes) and never a take referencing a half-written set of frames (new frames go to a
folder no take references, and the take switches to it atomically). What it can leave:

* temporary files ``.<name>.<random>.tmp<suffix>`` of an atomic write;
* hidden staging folders: ``.<take>.import-XXXX`` (per-frame files of ``convert images``, ``contours
  detect`` and ``inpaint``, see :mod:`liplab.dataset.assets`), ``.<stem>.export-XXXX`` (``export``, see
  :class:`liplab.io_utils.UnitWriter`), and those of older versions (``.<take>.inpainting-<pid>``);
* orphaned per-frame folders ``<subject>/<frames|frames_inpainted|contours>/<cam>/<name>`` that no take
  references (a conversion killed after copying its frames, or after switching the take to them but
  before removing the old ones).

:func:`find` lists them (``liplab validate`` reports each as a warning) and :func:`remove` deletes them
(``liplab validate --fix``). A live writer is never disturbed: writers hold a flock on their staging
folder and on the take they write (:func:`liplab.io_utils.path_lock`), and anything locked is skipped.
"""

from __future__ import annotations

import re
import shutil
from dataclasses import dataclass
from pathlib import Path

from liplab.dataset.take import ASSET_DIRS, Take
from liplab.errors import InputError
from liplab.io_utils import LockBusy, folder_lock, is_locked, path_lock, recover_one, staging_folders

_TMP = re.compile(r"^\.(?P<stem>.+)\.[A-Za-z0-9_]+\.tmp(?P<suffix>\.[A-Za-z0-9]+)?$")
IMPORT = "import"  # kind of convert images' staging folders: .<take>.import-XXXX
_INPAINT = re.compile(r"^\.(?P<take>.+)\.(inpainting|old)-\d+$")


@dataclass
class Debris:
    path: Path
    message: str
    kind: str  # "tmp", "staging", "export", "orphan"


# ---------------------------------------------------------------------- per-frame folders
def asset_dirs(take: Take) -> set[Path]:
    """Folders (resolved) holding the per-frame assets ``take`` references."""
    dirs = set()
    for cam in take.cameras():
        for kind in take.asset_kinds(cam):
            try:
                dirs.update(p.parent.resolve() for p in take.assets(cam, kind))
            except InputError:
                pass
    return dirs


def referenced_dirs(subject_dir: Path) -> set[Path] | None:
    """Every per-frame folder referenced by a take of the subject folder; None when a take cannot be read
    (then nobody can tell which folders are orphans)."""
    keep = set()
    for path in sorted(subject_dir.glob("*.usdc")):
        if path.name.startswith("."):
            continue
        try:
            keep |= asset_dirs(Take.open(path))
        except InputError:
            return None
    return keep


def asset_folders(subject_dir: Path):
    """(folder, camera folder) of every visible ``<frames|frames_inpainted|contours>/<cam>/<name>``."""
    for top in ASSET_DIRS.values():
        base = subject_dir / top
        if not base.is_dir():
            continue
        for cam_dir in sorted(p for p in base.iterdir() if p.is_dir() and not p.name.startswith(".")):
            for d in sorted(p for p in cam_dir.iterdir() if p.is_dir() and not p.name.startswith(".")):
                yield d, cam_dir


def owner_names(name: str) -> list[str]:
    """Take names that may own the per-frame folder ``name``: ``T`` for ``T``, and ``T`` or ``T-2`` for
    ``T-2`` (a second folder of take ``T`` is ``T-2``, ``T-3``...)."""
    m = re.match(r"^(?P<take>.+)-\d+$", name)
    return [name] + ([m["take"]] if m else [])


def orphan_dirs(subject_dir: Path, *, take: str | None = None) -> list[Path]:
    """Visible per-frame folders of ``subject_dir`` no take references (only those ``take`` may own, if
    given); [] when a take is unreadable."""
    keep = referenced_dirs(subject_dir)
    if keep is None:
        return []
    out = []
    for d, _ in asset_folders(subject_dir):
        if take is not None and take not in owner_names(d.name):
            continue
        if d.resolve() not in keep:
            out.append(d)
    return out


def _owners_busy(subject_dir: Path, name: str) -> bool:
    return any(is_locked(subject_dir / f"{t}.usdc") for t in owner_names(name)
               if (subject_dir / f"{t}.usdc").is_file())


# ---------------------------------------------------------------------- finding
def find(root: str | Path) -> list[Debris]:
    """Debris of interrupted writers in the dataset at ``root`` (or in one subject folder)."""
    root = Path(root)
    folders = [root]
    if (root / "dataset.usda").is_file():
        folders += sorted(p for p in root.iterdir() if p.is_dir() and (p / "subject.usda").is_file())
    out = []
    for folder in folders:
        out += _in_folder(folder)
        if (folder / "subject.usda").is_file():
            out += _in_subject(folder)
    return out


def _in_folder(folder: Path, stem: str | None = None) -> list[Debris]:
    """Temporary files and export staging folders directly in ``folder`` (of ``stem`` only, if given)."""
    out = []
    for p in sorted(folder.glob(".*")):
        m = _TMP.match(p.name)
        if m and p.is_file() and (stem is None or m["stem"] == stem) and not _export_tmp(p):
            out.append(Debris(p, "leftover temporary file of an interrupted write (safe to delete)", "tmp"))
    for s in staging_folders(folder, stem, "export"):
        out.append(Debris(s, "staging folder of an interrupted `liplab export` (validate --fix finishes or "
                             "undoes it)", "export"))
    return out


def _export_tmp(p: Path) -> bool:
    """True for the temporary main file of an export staging folder that still exists: it belongs to
    that export's recovery (whether it exists tells committed from not)."""
    m = _TMP.match(p.name)
    token = p.name[len(m["stem"]) + 2:].split(".", 1)[0]
    return any(s.name.endswith(f"-{token}") for s in staging_folders(p.parent, m["stem"], "export"))


def _in_subject(subject_dir: Path) -> list[Debris]:
    out = []
    for top in ASSET_DIRS.values():
        base = subject_dir / top
        if not base.is_dir():
            continue
        for cam_dir in sorted(p for p in base.iterdir() if p.is_dir() and not p.name.startswith(".")):
            for s in staging_folders(cam_dir, None, IMPORT):
                out.append(Debris(s, "staging folder of an interrupted run writing per-frame files (convert "
                                     "images, contours detect, inpaint; safe to delete)", "staging"))
            for s in sorted(p for p in cam_dir.iterdir() if p.is_dir() and _INPAINT.match(p.name)):
                out.append(Debris(s, "staging folder of an interrupted `liplab inpaint` (safe to delete)", "staging"))
    for d in orphan_dirs(subject_dir):
        out.append(Debris(d, "per-frame folder no take references (left by an interrupted conversion; safe "
                             "to delete)", "orphan"))
    return out


def find_beside(path: str | Path) -> list[Debris]:
    """Debris of interrupted writes of the USD file ``path`` (an export output or a take) beside it."""
    path = Path(path)
    return _in_folder(path.parent, path.stem)


# ---------------------------------------------------------------------- removing
def remove(items: list[Debris]) -> list[Debris]:
    """Remove ``items`` (from :func:`find`), skipping anything a live writer holds; returns those removed."""
    done = []
    for d in items:
        try:
            if _remove_one(d):
                done.append(d)
        except LockBusy:
            continue
    return done


def _remove_one(d: Debris) -> bool:
    p = d.path
    if not (p.exists() or p.is_symlink()):
        return False
    if d.kind == "export":
        with folder_lock(p.parent):  # what a starting export holds while it recovers and creates its staging
            with path_lock(p, blocking=False) as exists:  # its writer holds this while it lives
                if exists:
                    recover_one(p)
        return not p.exists()
    if d.kind == "staging":
        with path_lock(p, blocking=False) as exists:  # convert images holds its staging folder locked
            if exists:
                shutil.rmtree(p, ignore_errors=True)
        return not p.exists()
    if d.kind == "tmp":
        m = _TMP.match(p.name)
        final = p.parent / f"{m['stem']}{m['suffix'] or ''}"
        # an atomic write in progress: a take's writer holds the take (or, for a new take, its folder)
        if _export_tmp(p) or is_locked(final) or is_locked(p.parent):
            return False
        p.unlink(missing_ok=True)
        return True
    if d.kind == "orphan":
        subject_dir = p.parent.parent.parent
        # conversions switch a take to new frames under the take's lock, or for a new take under the
        # subject folder's: holding the latter and finding the owners unlocked, nobody is switching
        with path_lock(subject_dir, blocking=False):
            if _owners_busy(subject_dir, p.name) or p not in orphan_dirs(subject_dir):
                return False
            shutil.rmtree(p, ignore_errors=True)
        return True
    return False
