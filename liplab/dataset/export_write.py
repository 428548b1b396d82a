"""Writing an export to disk: checks of the output path, the root layer and its sidecar folders installed as
one unit, ``pxr.UsdValidation`` before the commit (``liplab export``, mesh and blendshape-rig exports alike).

Sidecars (``<stem>_plate``, ``<stem>_clips``, ``<stem>_residual``) are built in the hidden staging folder of a
:class:`liplab.io_utils.UnitWriter` and renamed into place under names the file being replaced does not
reference (``<stem>_plate``, or ``<stem>_plate-2`` while an old ``<stem>_plate`` is still in use); the USD
file is written to a temporary file beside it and renamed last, after validation has passed on it; the old
sidecars are deleted after that rename. So at every moment, even after a kill, the USD file in place
references a complete set of sidecars, the old or the new. A failed export (bad input, an error, Ctrl-C)
leaves neither a partial file nor sidecars behind; what a killed one leaves is removed by the next export to
the same file or by ``liplab validate --fix``. Exports never write over a dataset's own layers (dataset.usda,
subject.usda, takes). A ``.usdz`` packages the root layer and the sidecars in one archive.
"""

from __future__ import annotations

import os
from pathlib import Path

from liplab.dataset._layer import write_layer
from liplab.errors import InputError, LiplabError

__all__ = ["SUFFIXES", "check_out", "check_not_dataset", "check_sidecars", "stage_sidecars", "os_error", "write_export",
           "old_sidecars"]

SUFFIXES = (".usd", ".usda", ".usdc", ".usdz")


def check_out(out: Path, overwrite: bool) -> None:
    """InputError unless ``out`` is a writable USD file name (``overwrite``: it may exist)."""
    if out.suffix.lower() not in SUFFIXES:
        raise InputError(f"output {out} must end in {', '.join(SUFFIXES)}")
    if out.suffix != out.suffix.lower():
        raise InputError(f"output {out}: use a lower-case extension ({out.suffix.lower()})")
    folder = out.parent
    if not folder.is_dir():
        raise InputError(f"output folder does not exist: {folder}")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InputError(f"output folder is not writable: {folder}")
    if out.is_dir():
        raise InputError(f"output {out} is a folder")
    if out.exists() and not overwrite:
        raise InputError(f"{out} already exists (use --overwrite to replace it)")


def check_not_dataset(out: Path, take, label: str) -> None:
    """InputError if writing ``out`` would destroy ``take``'s file or a layer of a liplab dataset."""
    from liplab.dataset.dataset import dataset_file

    if out.resolve() == Path(take.path).resolve():
        raise InputError(f"refusing to export take {label} onto its own file {out}")
    if out.suffix == ".usdc" and (out.resolve().parent / "subject.usda").is_file():
        raise InputError(f"refusing to write {out.name} into the subject folder {out.parent}: a .usdc there is "
                         f"listed as a take of the dataset; export elsewhere")
    owner = dataset_file(out)
    if owner:
        raise InputError(f"refusing to export onto {out}: it is {owner}; export elsewhere")


def os_error(err: OSError, out: Path) -> InputError:
    reason = err.strerror or type(err).__name__
    where = err.filename or out
    return InputError(f"could not write {out}: {reason} ({where})")


def write_export(layer, out: Path, unit, sidecars: dict, *, validate: bool, result) -> list[Path]:
    """Write the root layer ``layer`` to ``out`` and install the sidecars as one unit (``unit``, a
    :class:`liplab.io_utils.UnitWriter` of ``out``): validated before the rename that commits it; old sidecar
    folders of ``out`` go after the commit. ``sidecars``: {kind: (staged folder, final name)}; ``result``
    gets the validation warnings (``.warnings``). Returns every file written, ``out`` first."""
    if out.suffix == ".usdz":
        from pxr import Sdf

        inner = unit.dir / f"{out.stem}.usdc"
        write_layer(layer, inner)

        def write_package(tmp: Path) -> None:
            writer = Sdf.ZipFileWriter.CreateNew(str(tmp))
            writer.AddFile(str(inner), inner.name)  # the root layer must come first
            for folder, name in sidecars.values():
                for f in sorted(folder.rglob("*")):
                    if f.is_file():
                        writer.AddFile(str(f), f"{name}/{f.relative_to(folder).as_posix()}")
            if not writer.Save():
                raise InputError(f"could not write the package {out}")
            del writer
            if validate:
                result.warnings = _validate(tmp, out)

        unit.commit(write_package)
        return [out]

    def write_main(tmp: Path) -> None:
        write_layer(layer, tmp)
        if validate:
            result.warnings = _validate(tmp, out)

    unit.commit(write_main, remove=old_sidecars(out) if unit.overwrite else [])
    files = []
    for _, name in sidecars.values():
        files += sorted(f for f in (out.parent / name).rglob("*") if f.is_file())
    return [out] + files


def old_sidecars(out: Path) -> list[str]:
    """Sidecar folders an earlier export to ``out`` may have written: ``<stem>_plate`` / ``<stem>_clips`` (mesh
    export), ``<stem>_residual`` (blendshape rig), or ``-2``, ``-3``... versions of them (a re-export writes
    beside the old set, see UnitWriter). A re-export replaces all of them, whichever kind wrote them."""
    import re

    pat = re.compile(rf"^{re.escape(out.stem)}_(plate|clips|residual)(-\d+)?$")
    return sorted(p.name for p in out.parent.iterdir() if pat.match(p.name) and p.is_dir())


def _validate(tmp: Path, out: Path) -> list[str]:
    """UsdValidation on the written (temporary) file: errors raise, warnings are returned."""
    from liplab.dataset.validate import usd_validation_errors

    found = usd_validation_errors(tmp)
    errs = [f"[{name}] {msg}" for sev, name, msg in found if sev == "error"]
    if errs:
        raise LiplabError(f"export {out.name} failed USD validation ({len(errs)} error(s)); first: {errs[0]}")
    return [f"[{name}] {msg}" for sev, name, msg in found if sev != "error"]


def check_sidecars(out: Path, kinds, overwrite: bool) -> None:
    """InputError if a sidecar folder ``<stem>_<kind>`` of ``out`` exists and ``overwrite`` is off (a .usdz
    packages its sidecars: nothing is written beside it)."""
    if out.suffix == ".usdz" or overwrite:
        return
    for kind in kinds:
        folder = out.parent / f"{out.stem}_{kind}"
        if folder.exists():
            raise InputError(f"{folder} already exists (use --overwrite to replace it)")


def stage_sidecars(unit, out: Path, kinds) -> dict:
    """{kind: (folder to fill in ``unit``'s staging area, final name)} of the sidecar folders ``<stem>_<kind>``."""
    if out.suffix == ".usdz":  # packaged: the sidecars keep their plain names inside the archive
        return {k: (unit.dir / "new" / f"{out.stem}_{k}", f"{out.stem}_{k}") for k in kinds}
    return {k: unit.sidecar(f"{out.stem}_{k}") for k in kinds}  # beside the file: names the old file does not use
