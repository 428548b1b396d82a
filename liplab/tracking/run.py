"""Tracking a dataset: identity once per subject, then every take; results written into the takes.

What is written (every take file atomically through :meth:`Take.save`)::

    <S>/subject.usda   /Subject/tracker: alpha (K,) float64, scale () float64 (model→world cm per
                       model unit), residual (), frames (), identity_frames (), model_topology,
                       landmark_source, fingerprint (strings; the fit's inputs, to reuse it)
    <S>/<take>.usdc    /Take/Tracker/Coarse: UsdGeom.Mesh, tracker faces, time-sampled points C_f
                       (world, cm). Per-frame arrays: liplab:pose (matrix4d, model→world similarity
                       [[sR, t], [0, 1]]), liplab:weights (75,) float32, liplab:tracked bool,
                       liplab:residual float32 (median landmark distance in percent of the
                       inter-ocular distance, NaN when untracked), liplab:landmarks (68, 2) float32
                       (the landmarks fitted, NaN where missing). Static: liplab:landmarkSource,
                       liplab:modelTopology, liplab:blendshapeNames, liplab:untracked (int),
                       liplab:framesPerSecond, liplab:settings (JSON).

A frame that could not be tracked keeps the previous tracked frame's shape, pose and weights
(USD points cannot be NaN) and has ``tracked = False``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from liplab.errors import InputError
from liplab.tracking.fit import Identity, Track, TrackerSettings, fit_identity, track
from liplab.tracking.landmarks import LandmarkSource, get_source
from liplab.tracking.model import FaceModel

__all__ = ["REFERENCE_TAKE", "subject_identity", "track_take", "write_track", "track_dataset", "TakeResult",
           "TrackSummary"]

REFERENCE_TAKE = "reference"
IDENTITY_GROUP = "tracker"
COARSE = "Tracker/Coarse"


@dataclass
class TrackSummary:
    """What :func:`track_dataset` did: per-take results, human-readable lines, takes it could not track."""

    results: list = field(default_factory=list)
    lines: list = field(default_factory=list)
    failed: list = field(default_factory=list)


@dataclass
class TakeResult:
    subject: str
    take: str
    path: Path
    frames: int
    untracked: int
    fps: float
    reasons: dict = field(default_factory=dict)


def _reference_take(subject):
    if REFERENCE_TAKE not in subject.takes():
        raise InputError(f"subject {subject.name} has no reference capture (take {REFERENCE_TAKE!r}, a neutral "
                         f"frame of the monocular camera); the tracker estimates the identity from it")
    return subject.take(REFERENCE_TAKE)


def subject_identity(subject, model: FaceModel, source: LandmarkSource, camera: str = "mono",
                     settings: TrackerSettings | None = None, *, identity_frames: int = 0, refit: bool = False,
                     write: bool = True) -> tuple[Identity, bool]:
    """The subject's tracker identity, fitted once and stored in the subject layer.

    Fitted on every frame of the reference take plus the first ``identity_frames`` frames of each
    other take of the same camera. The stored identity is reused when it was fitted on exactly
    the same inputs (landmarks, cameras, model topology, landmark source, settings: a fingerprint
    is stored with it), so re-tracking some takes never changes the identity the others were
    tracked with; ``refit`` forces a new fit. Returns ``(identity, fitted_now)``.
    """
    st = settings or TrackerSettings()
    ref = _reference_take(subject)
    frames = []
    lm = source.landmarks(ref, camera)
    cam = ref.read_camera(camera)
    frames += [(lm[i], cam) for i in range(len(lm))]
    if identity_frames > 0:
        for name in subject.takes():
            if name == REFERENCE_TAKE:
                continue
            tk = subject.take(name)
            if camera not in tk.cameras():
                continue
            lm_t = source.landmarks(tk, camera)
            cam_t = tk.read_camera(camera)
            frames += [(lm_t[i], cam_t) for i in range(min(identity_frames, len(lm_t)))]
    fingerprint = _fingerprint(frames, model, source, st)
    if not refit and IDENTITY_GROUP in subject.array_groups():
        arr = subject.read_arrays(IDENTITY_GROUP)
        if str(arr.get("fingerprint", "")) == fingerprint and np.shape(arr.get("alpha")) == (model.n_identity,):
            return Identity(alpha=np.asarray(arr["alpha"], float), scale=float(arr["scale"]),
                            residual=float(arr.get("residual", np.nan)), frames=int(arr.get("frames", 0))), False
    ident = fit_identity(model, frames, st, what=f"subject {subject.name} reference capture")
    if write:
        subject.write_arrays(IDENTITY_GROUP, {
            "alpha": np.asarray(ident.alpha, np.float64), "scale": np.asarray(ident.scale, np.float64),
            "residual": np.asarray(ident.residual, np.float64), "frames": np.asarray(ident.frames, np.int64),
            "identity_frames": np.asarray(int(identity_frames), np.int64),
            "model_topology": np.array(model.topology_hash), "landmark_source": np.array(source.name),
            "fingerprint": np.array(fingerprint)})
    return ident, True


def _fingerprint(frames, model: FaceModel, source: LandmarkSource, st: TrackerSettings) -> str:
    """Hash of everything the identity fit depends on."""
    import hashlib
    import json

    h = hashlib.sha1(json.dumps([model.topology_hash, source.name, st.to_dict()], sort_keys=True).encode())
    for lm, cam in frames:
        h.update(np.ascontiguousarray(lm, "<f8").tobytes())
        for a in (cam.K, cam.R, cam.t, cam.dist):
            h.update(np.ascontiguousarray(a, "<f8").tobytes())
    return h.hexdigest()[:16]


def track_take(take, model: FaceModel, identity: Identity, source: LandmarkSource, camera: str = "mono",
               settings: TrackerSettings | None = None) -> tuple[Track, np.ndarray]:
    """Track one take in memory; returns ``(track, landmarks used (F, 68, 2))``."""
    if camera not in take.cameras():
        raise InputError(f"take {take.name} has no camera {camera!r} (has: {', '.join(take.cameras()) or 'none'})")
    cam = take.read_camera(camera)
    lm = source.landmarks(take, camera)
    n = take.num_frames
    if n and len(lm) != n:
        raise InputError(f"take {take.name}: {len(lm)} frames of landmarks but the take has {n} frames")
    return track(model, identity, lm, cam, settings, what=f"take {take.name}"), lm


def write_track(take, model: FaceModel, identity: Identity, tr: Track, landmarks: np.ndarray, *,
                source_name: str, settings: TrackerSettings, overwrite: bool = False) -> Path:
    """Write C_f (world, cm), pose, weights, tracked flags into the take and save it atomically."""
    if "Coarse" in take.meshes() and not overwrite:
        raise InputError(f"take {take.name} already has a Coarse tracker mesh (use --overwrite to replace it)")
    C = tr.vertices(model, identity)
    if not np.isfinite(C).all():   # never a silent wrong mesh
        raise InputError(f"take {take.name}: the tracked mesh has non-finite vertices")
    take.write_mesh("Coarse", C.astype(np.float32), model.faces.astype(np.int32), overwrite=True)
    take.write_frame_data(COARSE, "pose", tr.pose.astype(np.float64))
    take.write_frame_data(COARSE, "weights", tr.weights.astype(np.float32))
    take.write_frame_data(COARSE, "tracked", tr.tracked.astype(bool))
    take.write_frame_data(COARSE, "residual", tr.residual.astype(np.float32), allow_nan=True)
    take.write_frame_data(COARSE, "landmarks", np.asarray(landmarks, np.float32), allow_nan=True)
    take.write_attribute(COARSE, "landmarkSource", source_name)
    take.write_attribute(COARSE, "modelTopology", model.topology_hash)
    take.write_attribute(COARSE, "blendshapeNames", list(model.blendshape_names))
    take.write_attribute(COARSE, "untracked", int(tr.n_untracked))
    take.write_attribute(COARSE, "framesPerSecond", float(len(tr.tracked) / max(tr.seconds, 1e-9)))
    take.write_attribute(COARSE, "settings", settings.to_dict())
    return take.save()


def _select(names: list[str], wanted: list[str] | None, what: str, where: str) -> list[str]:
    if not wanted:
        return names
    missing = [w for w in wanted if w not in names]
    if missing:
        raise InputError(f"{where} has no {what} {', '.join(missing)} (has: {', '.join(names) or 'none'})")
    return [n for n in names if n in wanted]


def track_dataset(root, *, subjects: list[str] | None = None, takes: list[str] | None = None,
                  overwrite: bool = False, landmarks: str | LandmarkSource = "synthetic", camera: str = "mono",
                  model: FaceModel | str | None = None, settings: TrackerSettings | None = None,
                  identity_frames: int = 0) -> TrackSummary:
    """Track the selected takes of a dataset and write the results.

    Everything is checked first (subjects, takes, reference captures, existing Coarse meshes,
    the model), so a refusal writes nothing. A take in which no frame can be tracked (e.g. no
    face in any frame) is not written and is listed in ``summary.failed`` with its reason; the
    other takes are still tracked and written.
    """
    from liplab.dataset import Dataset
    from liplab.log import progress

    st = settings or TrackerSettings()
    ds = Dataset.open(root)
    if model is None:
        model = FaceModel.for_dataset(ds.root)
    elif not isinstance(model, FaceModel):
        model = FaceModel.load(model)
    source = get_source(landmarks)
    subj_names = _select(ds.subjects(), subjects, "subject(s)", f"dataset {ds.root}")
    plan = []
    for sname in subj_names:
        subj = ds.subject(sname)
        _reference_take(subj)
        names = subj.takes()
        chosen = [n for n in names if n in takes] if takes else names
        if takes and not chosen:
            continue
        for n in chosen:
            plan.append((subj, n))
    if takes:
        found = {n for _, n in plan}
        missing = [t for t in takes if t not in found]
        if missing:
            raise InputError(f"no selected subject has take(s) {', '.join(missing)}")
    if not plan:
        raise InputError(f"dataset {ds.root}: nothing to track")
    if not overwrite:
        done = [f"{s.name}/{n}" for s, n in plan if "Coarse" in s.take(n).meshes()]
        if done:
            raise InputError(f"{len(done)} take(s) already have a Coarse tracker mesh ({', '.join(done[:4])}"
                             f"{' ...' if len(done) > 4 else ''}); use --overwrite to replace them")
    out = TrackSummary()
    results, lines, failed = out.results, out.lines, out.failed
    identities: dict[str, Identity] = {}
    for subj, name in progress(plan, desc="track", total=len(plan), unit="take"):
        if subj.name not in identities:
            ident, fitted = subject_identity(subj, model, source, camera, st, identity_frames=identity_frames)
            identities[subj.name] = ident
            if fitted:
                lines.append(f"{subj.dir / 'subject.usda'}: /Subject/{IDENTITY_GROUP} identity (alpha, scale "
                             f"{ident.scale:.4g} cm/unit) fitted on {ident.frames} frame(s), median landmark "
                             f"distance {ident.residual:.2f}% of the inter-ocular distance")
        ident = identities[subj.name]
        take = subj.take(name)
        try:
            tr, lm = track_take(take, model, ident, source, camera, st)
        except InputError as err:
            failed.append(f"{subj.name}/{name}: {err}")
            continue
        path = write_track(take, model, ident, tr, lm, source_name=source.name, settings=st, overwrite=overwrite)
        F = len(tr.tracked)
        res = TakeResult(subj.name, name, path, F, tr.n_untracked, F / max(tr.seconds, 1e-9), tr.reasons)
        results.append(res)
        extra = ""
        if tr.n_untracked:
            first = sorted(tr.reasons)[:5]
            extra = (f"; {tr.n_untracked} untracked frame(s) hold the previous shape "
                     f"(frames {', '.join(map(str, first))}{' ...' if tr.n_untracked > 5 else ''}: "
                     f"{tr.reasons[first[0]]})")
        lines.append(f"{path}: /Take/{COARSE} ({F} frames, {model.n_vertices} vertices, pose, weights, tracked) "
                     f"at {res.fps:.0f} frames/s{extra}")
    return out
