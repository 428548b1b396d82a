"""`liplab validate`: liplab's own checks of a dataset/subject/take plus OpenUSD's validators.

Our checks: stage metadata (cm, Y up, fps, frame range, default prim),
topology (triangles, indices in range, one vertex count for all frames),
finite points, one frame count for every series of a take, time samples once
per frame, cameras readable and consistent, every asset inside the dataset
root and present on disk (first/last image size against the camera), category
labels per frame, proper manifold triangles (no repeated vertex, no duplicate,
no edge of more than two triangles, no zero area), tracker poses that are
similarity transforms, and debris of interrupted writers (temporary files,
staging folders, per-frame folders no take references: :mod:`liplab.dataset.debris`),
which ``fix=True`` removes. Then every validator registered with
``pxr.UsdValidation`` runs on each layer's stage (``UsdUtils.ComplianceChecker``
no longer exists in usd-core 26).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from liplab.errors import InputError

ERROR, WARNING = "error", "warning"


@dataclass
class Issue:
    severity: str
    where: str
    message: str

    def __str__(self) -> str:
        return f"{self.severity}: {self.where}: {self.message}"


@dataclass
class Report:
    checked: list[str] = field(default_factory=list)
    issues: list[Issue] = field(default_factory=list)
    fixed: list[str] = field(default_factory=list)  # debris removed by fix=True

    def error(self, where, msg):
        self.issues.append(Issue(ERROR, str(where), msg))

    def warning(self, where, msg):
        self.issues.append(Issue(WARNING, str(where), msg))

    @property
    def errors(self) -> list[Issue]:
        return [i for i in self.issues if i.severity == ERROR]

    @property
    def warnings(self) -> list[Issue]:
        return [i for i in self.issues if i.severity == WARNING]


def validate_path(path: str | Path, *, usd_validators: bool = True, deep: bool = True,
                  fix: bool = False) -> Report:
    """Validate a dataset folder, a subject folder, a take (.usdc) or any USD layer; with ``fix``, remove
    the debris of interrupted writers found there (never anything a live writer holds)."""
    from liplab.dataset import debris

    path = Path(path)
    report = Report()
    if not path.exists():
        if path.suffix != ".usdc" and Path(f"{path}.usdc").is_file():
            path = Path(f"{path}.usdc")  # DATASET/SUBJECT/TAKE, as info and export take it
        else:
            raise InputError(f"nothing to validate: {path} does not exist")
    if path.is_dir() and (path / "dataset.usda").is_file():
        _validate_dataset(path, report, usd_validators, deep)
        found = debris.find(path)
    elif path.is_dir() and (path / "subject.usda").is_file():
        _validate_subject_dir(path, report, usd_validators, deep)
        found = debris.find(path)
    elif path.is_file() and path.name == "dataset.usda":
        _validate_dataset(path.parent, report, usd_validators, deep)
        found = debris.find(path.parent)
    elif path.is_file() and path.suffix in (".usd", ".usda", ".usdc", ".usdz"):
        from liplab.dataset._layer import open_layer

        found = debris.find_beside(path)
        try:
            layer = open_layer(path) if path.suffix != ".usdz" else None
        except InputError as err:
            report.error(path, str(err))
            layer = None
        if layer is not None and layer.GetPrimAtPath("/Take") is not None and \
                layer.GetAttributeAtPath("/Take.liplab:format") is not None and \
                layer.GetAttributeAtPath("/Take.liplab:format").default == "liplab-take":
            _validate_take(path, report, usd_validators, deep)
        elif layer is not None or path.suffix == ".usdz":
            report.checked.append(str(path))
            if layer is not None:
                _stage_metadata(path, layer, report, None)
            if usd_validators:
                _usd_validation(path, report)
    else:
        raise InputError(f"{path} is not a liplab dataset, subject folder or USD file")
    if fix and found:
        removed = debris.remove(found)
        report.fixed = [str(d.path) for d in removed]
        found = [d for d in found if d not in removed]
    for d in found:
        report.warning(d.path, d.message)
    return report


# ---------------------------------------------------------------------- dataset / subject
def _validate_dataset(root: Path, report: Report, usd_validators: bool, deep: bool) -> None:
    from liplab.dataset import Dataset

    report.checked.append(str(root / "dataset.usda"))
    try:
        ds = Dataset.open(root)
    except InputError as err:
        report.error(root / "dataset.usda", str(err))
        return
    from liplab.dataset._layer import open_layer

    _stage_metadata(root / "dataset.usda", open_layer(root / "dataset.usda"), report, None)
    if usd_validators:
        _usd_validation(root / "dataset.usda", report)
    listed = ds.subjects()
    for name in listed:
        if not (root / name / "subject.usda").is_file():
            report.error(root / "dataset.usda", f"subject {name} is listed but {root / name / 'subject.usda'} is missing")
            continue
        _validate_subject_dir(root / name, report, usd_validators, deep)
    for d in sorted(p for p in root.iterdir() if p.is_dir() and (p / "subject.usda").is_file()):
        if d.name not in listed:
            report.warning(d, "subject folder is not listed in dataset.usda (add it with Dataset.add_subject)")
    _check_manifest(ds, report)


def _check_manifest(ds, report: Report) -> None:
    """The stored manifest (liplab.dataset.manifest) is readable and names only takes that exist."""
    from liplab.dataset import manifest as mf

    where = ds.root / "dataset.usda"
    try:
        stored = mf.read_stored(ds)
    except InputError as err:
        report.error(where, str(err))
        return
    if stored is None:
        return
    try:
        mf.check_against(stored, ds)
    except InputError as err:
        # a take deleted after its role was declared: the manifest ignores it, but say so
        report.warning(where, f"{err} (the manifest ignores it; its next edit drops it)")


def _validate_subject_dir(folder: Path, report: Report, usd_validators: bool, deep: bool) -> None:
    from liplab.dataset._layer import open_layer

    spath = folder / "subject.usda"
    report.checked.append(str(spath))
    try:
        layer = open_layer(spath, "subject layer")
    except InputError as err:
        report.error(spath, str(err))
        return
    if layer.GetPrimAtPath("/Subject") is None:
        report.error(spath, "no /Subject prim: not a liplab subject layer")
    else:
        _stage_metadata(spath, layer, report, None)
        _check_reference(spath, layer, report)
        if usd_validators:
            _usd_validation(spath, report)
    for take in sorted(p for p in folder.glob("*.usdc") if not p.name.startswith(".")):
        _validate_take(take, report, usd_validators, deep)


def _check_reference(where: Path, layer, report: Report) -> None:
    from pxr import UsdGeom

    from liplab.dataset._layer import open_stage

    stage = open_stage(layer)
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Subject/Reference"))
    if not mesh:
        return
    pts = np.asarray(mesh.GetPointsAttr().Get() or [], dtype=np.float32).reshape(-1, 3)
    counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get() or [])
    idx = np.asarray(mesh.GetFaceVertexIndicesAttr().Get() or [])
    if _check_topology(where, "Reference", len(pts), counts, idx, report):
        _check_areas(where, "Reference", pts, idx, report)
    if not np.isfinite(pts).all():
        report.error(where, "reference points have NaN or Inf coordinates")


# ---------------------------------------------------------------------- takes
def _majority(counts: list[int]) -> int:
    """The take's frame count for validation: the count most series agree on (ties: the larger)."""
    if not counts:
        return 0
    values, freq = np.unique(counts, return_counts=True)
    return int(values[freq == freq.max()].max())


def _stage_metadata(where: Path, layer, report: Report, take, n: int = 0) -> None:
    from pxr import UsdGeom

    from liplab.dataset._layer import open_stage

    stage = open_stage(layer)
    if not stage.HasAuthoredMetadata("metersPerUnit"):
        report.error(where, "metersPerUnit is not authored (liplab scenes are in cm: 0.01)")
    elif abs(UsdGeom.GetStageMetersPerUnit(stage) - 0.01) > 1e-12:
        report.error(where, f"metersPerUnit is {UsdGeom.GetStageMetersPerUnit(stage)}, expected 0.01 (cm)")
    if not stage.HasAuthoredMetadata("upAxis"):
        report.error(where, "upAxis is not authored (expected Y)")
    elif UsdGeom.GetStageUpAxis(stage) != UsdGeom.Tokens.y:
        report.error(where, f"upAxis is {UsdGeom.GetStageUpAxis(stage)}, expected Y")
    if not stage.GetDefaultPrim():
        report.error(where, "defaultPrim is not set")
    if take is None:
        return
    for key in ("timeCodesPerSecond", "framesPerSecond", "startTimeCode", "endTimeCode"):
        if not stage.HasAuthoredMetadata(key):
            report.error(where, f"{key} is not authored")
    if stage.GetTimeCodesPerSecond() != stage.GetFramesPerSecond():
        report.error(where, f"timeCodesPerSecond {stage.GetTimeCodesPerSecond()} != framesPerSecond "
                            f"{stage.GetFramesPerSecond()} (one time code must be one frame)")
    if n and stage.GetEndTimeCode() != take.start + n - 1:
        report.error(where, f"endTimeCode is {stage.GetEndTimeCode():g} but the take has {n} frames from "
                            f"{take.start} (expected {take.start + n - 1})")


def _check_topology(where, which: str, V: int, counts, idx, report: Report) -> bool:
    if len(counts) == 0:
        report.error(where, f"{which}: no faces")
        return False
    if np.any(np.asarray(counts) != 3):
        report.error(where, f"{which}: {int(np.sum(np.asarray(counts) != 3))} faces are not triangles")
        return False
    if len(idx) != 3 * len(counts):
        report.error(where, f"{which}: faceVertexIndices has {len(idx)} entries for {len(counts)} triangles")
        return False
    if V and (np.min(idx) < 0 or np.max(idx) >= V):
        report.error(where, f"{which}: face indices {np.min(idx)}..{np.max(idx)} outside 0..{V - 1}")
        return False
    from liplab.dataset._values import topology_problem

    problem = topology_problem(np.asarray(idx).reshape(-1, 3))
    if problem:
        report.error(where, f"{which}: {problem}")
        return False
    return True


def _check_areas(where, which: str, points, idx, report: Report) -> None:
    from liplab.dataset.take import zero_area_triangles

    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if not len(pts) or not np.isfinite(pts).all():
        return
    bad = zero_area_triangles(pts, np.asarray(idx).reshape(-1, 3))
    if bad.size:
        report.error(where, f"{which}: {bad.size} degenerate triangle(s) with zero area in the first frame "
                            f"(first: triangle {int(bad[0])})")


def _validate_take(path: Path, report: Report, usd_validators: bool, deep: bool) -> None:
    from pxr import UsdGeom

    from liplab.dataset.take import Take, mesh_path

    report.checked.append(str(path))
    try:
        take = Take.open(path)
    except InputError as err:
        report.error(path, str(err))
        return
    layer = take._layer
    fmt = layer.GetAttributeAtPath("/Take.liplab:format")
    if fmt is None:
        report.warning(path, "/Take has no liplab:format attribute (not written by liplab?)")
    series = take._series()
    n = _majority([c for _, c in series])
    _stage_metadata(path, layer, report, take, n)
    # one frame count, time codes start..start+n-1, for every series
    for attr_path, count in series:
        times = list(layer.ListTimeSamplesForPath(attr_path))
        if count != n:
            report.error(path, f"{attr_path} has {count} frames, the take has {n} (its other series)")
        if times != [float(take.start + i) for i in range(count)]:
            report.error(path, f"{attr_path} is not sampled once per frame from time code {take.start}")
    for which in take.meshes():
        mp = mesh_path(which)
        mesh = UsdGeom.Mesh(take.stage.GetPrimAtPath(mp))
        counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get() or [])
        idx = np.asarray(mesh.GetFaceVertexIndicesAttr().Get() or [])
        first = layer.QueryTimeSample(mp.AppendProperty("points"), float(take.start))
        V = len(first) if first is not None else 0
        if not _check_topology(path, which, V, counts, idx, report):
            continue
        if first is not None:
            _check_areas(path, which, first, idx, report)
        if mesh.GetSubdivisionSchemeAttr().Get() != UsdGeom.Tokens.none:
            report.warning(path, f"{which}: subdivisionScheme is not 'none' (DCC tools will subdivide it)")
        if layer.GetNumTimeSamplesForPath(mp.AppendProperty("extent")) != \
                layer.GetNumTimeSamplesForPath(mp.AppendProperty("points")):
            report.error(path, f"{which}: extent is not authored for every frame")
        if deep:
            try:
                pts = take.read_mesh(which)
            except InputError as err:
                report.error(path, str(err))
                continue
            finite = np.isfinite(pts).all(axis=(1, 2))
            if not finite.all():
                report.error(path, f"{which}: frame {int(np.flatnonzero(~finite)[0])} has NaN or Inf points "
                                   f"({int(np.sum(~finite))} frames)")
    for cam in take.cameras():
        calibrated = take.has_calibration(cam)
        size = None
        if calibrated:
            try:
                c = take.read_camera(cam)
                size = (c.width, c.height)
            except InputError as err:
                report.error(path, str(err))
        kinds = take.asset_kinds(cam)
        if kinds and not calibrated:
            report.warning(path, f"camera {cam} has {', '.join(kinds)} assets but no calibration")
        for kind in kinds:
            _check_assets(path, take, cam, kind, size, report)
    if "pose" in take.frame_data("Tracker/Coarse"):
        from liplab.dataset.take import pose_problem

        try:
            problem = pose_problem(take.read_frame_data("Tracker/Coarse", "pose"))
        except InputError as err:
            problem = str(err)
        if problem:
            report.error(path, f"Tracker/Coarse pose {problem}")
    cats = take.categories()
    if cats is not None and n and len(cats) != n:
        report.error(path, f"{len(cats)} category labels for {n} frames")
    if usd_validators:
        _usd_validation(path, report)


def _check_assets(path: Path, take, cam: str, kind: str, size, report: Report) -> None:
    try:
        strings = take.asset_strings(cam, kind)
    except InputError as err:
        report.error(path, str(err))
        return
    missing, outside = [], []
    files = []
    for i, s in enumerate(strings):
        try:
            p = _resolve(take, s)
        except InputError:
            outside.append(i)
            continue
        files.append(p)
        if not p.is_file():
            missing.append(i)
    if outside:
        report.error(path, f"camera {cam} {kind}: {len(outside)} asset path(s) escape the dataset root "
                           f"(first: frame {outside[0]}, {strings[outside[0]]!r})")
    if missing:
        report.error(path, f"camera {cam} {kind}: {len(missing)} file(s) missing (first: frame {missing[0]}, "
                           f"{strings[missing[0]]})")
    present = [p for p in files if p.is_file()]
    if not present:
        return
    for p in {present[0], present[-1]}:
        try:
            if kind == "contours":
                from liplab.dataset.exr import read_exr

                chans, _ = read_exr(p)
                shape = next(iter(chans.values())).shape
                this = (shape[1], shape[0])
                if not {"inner", "outer"} <= set(chans):
                    report.error(path, f"camera {cam} contours {p.name}: channels {sorted(chans)}, "
                                       f"expected inner and outer")
            else:
                from liplab.dataset.images import read_image

                img = read_image(p)
                this = (img.shape[1], img.shape[0])
        except InputError as err:
            report.error(path, f"camera {cam} {kind}: {err}")
            continue
        if size is not None and this != size:
            report.error(path, f"camera {cam} {kind} {p.name} is {this[0]}x{this[1]}, camera is "
                               f"{size[0]}x{size[1]}")


def _resolve(take, s: str) -> Path:
    from liplab.dataset._values import resolve_asset

    return resolve_asset(s, take.path.parent, take.root)


# ---------------------------------------------------------------------- OpenUSD validators
def usd_validation_errors(path: str | Path) -> list[tuple[str, str, str]]:
    """(severity, validator/error name, message) from every registered ``pxr.UsdValidation`` validator."""
    from pxr import Sdf, Usd, UsdValidation

    # A fresh read of the file (never a stale registry layer).
    layer = Sdf.Layer.Find(str(path))
    if layer is not None:
        layer.Reload(force=True)
    stage = Usd.Stage.Open(str(path), Usd.Stage.LoadAll)
    registry = UsdValidation.ValidationRegistry()
    validators = registry.GetOrLoadAllValidators()
    ctx = UsdValidation.ValidationContext(validators)
    out = []
    for err in ctx.Validate(stage):
        kind = err.GetType()
        if kind == UsdValidation.ValidationErrorType.Error:
            sev = ERROR
        elif kind == UsdValidation.ValidationErrorType.Warn:
            sev = WARNING
        else:
            continue
        validator = err.GetValidator()
        name = validator.GetMetadata().name if validator else err.GetName()
        out.append((sev, f"{name}.{err.GetName()}" if validator else err.GetName(), " ".join(err.GetMessage().split())))
    return out


def _usd_validation(path: Path, report: Report) -> None:
    try:
        found = usd_validation_errors(path)
    except Exception as err:  # noqa: BLE001 - a stage USD itself cannot open is an error to report
        report.error(path, f"OpenUSD could not open the stage: {' '.join(str(err).split())[:200]}")
        return
    for sev, name, msg in found:
        (report.error if sev == ERROR else report.warning)(path, f"[{name}] {msg}")
