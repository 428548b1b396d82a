"""Per-frame asset folders written as one unit with the take that references them.

A stage that writes a camera's per-frame files (``convert images``, ``contours detect``, ``inpaint``)
writes them into a hidden staging folder ``<subject>/<frames|contours|frames_inpainted>/<cam>/.<take>.import-XXXX``
(locked while it lives, so ``liplab validate --fix`` leaves it alone), then :func:`install` renames it
to a folder no take references yet (``<take>``, or ``<take>-2``, ``-3``... while the old one is in
use), points the take at it and saves the take, and only then removes the folder the take referenced
before. The take file's atomic rename is the commit point: a kill at any moment leaves the take with
its old, complete set of files or with the new one, and at most debris that the next run of the stage
on the take (or ``validate --fix``) removes.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path

from liplab.dataset.take import ASSET_DIRS, take_lock
from liplab.io_utils import fresh_dir, path_lock


@contextlib.contextmanager
def staging(take, cam: str, kind: str):
    """A fresh, locked staging folder for new ``kind`` files of camera ``cam`` of ``take``; removed with
    whatever it holds (and the camera folders created for it, when still empty) unless :func:`install`ed."""
    from liplab.dataset import debris

    cam_dir = take.default_asset_dir(cam, kind).parent
    made = [d for d in (cam_dir.parent, cam_dir) if not d.exists()]
    cam_dir.mkdir(parents=True, exist_ok=True)
    # stale staging folders of killed runs on this take go first
    debris.remove([debris.Debris(p, "", "staging") for p in debris.staging_folders(cam_dir, take.name, debris.IMPORT)])
    folder = Path(tempfile.mkdtemp(prefix=f".{take.name}.{debris.IMPORT}-", dir=cam_dir))
    try:
        with path_lock(folder):  # alive: validate --fix leaves it alone
            yield folder
    finally:
        shutil.rmtree(folder, ignore_errors=True)  # gone already when installed
        if not folder.exists():
            for d in reversed(made):
                with contextlib.suppress(OSError):
                    d.rmdir()  # only when nothing was installed there


def install(take, cam: str, kind: str, folder: Path, names: list[str], *, before_save=None) -> tuple[Path, list[Path]]:
    """Make the files ``names`` of the staging ``folder`` the take's ``kind`` assets of ``cam``
    (:func:`install_many` of one camera). Returns (the new folder, the folders removed)."""
    outs, removed = install_many(take, kind, [(cam, folder, names)], before_save=before_save)
    return outs[0], removed


def install_many(take, kind: str, staged: list[tuple[str, Path, list[str]]], *,
                 before_save=None) -> tuple[list[Path], list[Path]]:
    """Make the staged files the take's ``kind`` assets of several cameras at once: ``staged`` lists
    (camera, staging folder, file names); one take save switches every camera (all or nothing).

    Under the take's writer lock and the subject folder's lock (cleanups of orphaned folders hold the
    latter, so they never see a new folder before the take that references it): each staging folder is
    renamed to a fresh folder, the asset paths are written, ``before_save(take)`` may add more, and the
    take is saved. Then the folders of these cameras' ``kind`` assets no take references any more are
    removed. Returns (the new folders in the order of ``staged``, the folders removed).
    """
    old = set()
    for cam, _, _ in staged:
        if kind in take.asset_kinds(cam):
            with contextlib.suppress(Exception):
                old |= {p.parent for p in take.assets(cam, kind)}
    outs: list[Path] = []
    with take_lock(take.path), path_lock(take.path.parent):
        for cam, _, names in staged:
            out = fresh_dir(take.default_asset_dir(cam, kind))
            take.write_assets(cam, kind, [out / n for n in names])
            outs.append(out)
        if before_save is not None:
            before_save(take)
        moved = []
        try:
            for (_, folder, _), out in zip(staged, outs):
                os.replace(folder, out)
                moved.append(out)
            take.save()
        except BaseException:
            for out in moved:
                shutil.rmtree(out, ignore_errors=True)  # ours, and the take was not switched to it
            raise
    return outs, remove_unreferenced(old, take)


def remove_unreferenced(old_dirs: set[Path], take) -> list[Path]:
    """Remove folders of per-frame files that ``take`` referenced before and no longer does, and orphaned
    folders of earlier, killed runs on the take.

    Only liplab's own per-take folders qualify (``<subject>/<frames|frames_inpainted|contours>/<cam>/<take>``
    or ``<take>-N``), and only when no take of the subject references them.
    """
    from liplab.dataset import debris

    subject_dir = take.path.parent.resolve()
    candidates = []
    for d in old_dirs:
        d = d.resolve()
        try:
            rel = d.relative_to(subject_dir)
        except ValueError:
            continue
        parts = rel.parts
        if (len(parts) == 3 and parts[0] in ASSET_DIRS.values() and take.name in debris.owner_names(parts[2])
                and d.is_dir()):
            candidates.append(d)
    # the subject folder's lock: a stage creating take <take>-N switches to its folder under it
    with path_lock(subject_dir):
        candidates += [d.resolve() for d in debris.orphan_dirs(subject_dir, take=take.name)]
        if not candidates:
            return []
        keep = debris.referenced_dirs(subject_dir)
        if keep is None:
            return []  # cannot tell what an unreadable take references: delete nothing
        removed = []
        for d in dict.fromkeys(candidates):
            if d not in keep and d.is_dir():
                shutil.rmtree(d, ignore_errors=True)
                removed.append(d)
    return removed
