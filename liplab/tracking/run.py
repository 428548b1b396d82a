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

import functools
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from liplab.dataset.select import select_names
from liplab.errors import InputError
from liplab.face_model import FaceModel
from liplab.tracking.fit import Identity, Track, TrackerSettings, fit_identity, track
from liplab.tracking.landmarks import LandmarkSource, get_source

__all__ = ["REFERENCE_TAKE", "subject_identity", "track_take", "write_track", "track_dataset", "TakeResult",
           "TrackSummary", "identity_task", "track_take_task"]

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



def track_dataset(root, *, subjects: list[str] | None = None, takes: list[str] | None = None,
                  overwrite: bool = False, landmarks: str | LandmarkSource = "synthetic", camera: str = "mono",
                  model: FaceModel | str | None = None, settings: TrackerSettings | None = None,
                  identity_frames: int = 0, executor=None) -> TrackSummary:
    """Track the selected takes of a dataset and write the results.

    Everything is checked first (subjects, takes, reference captures, existing Coarse meshes,
    the model), so a refusal writes nothing. A take in which no frame can be tracked (e.g. no
    face in any frame) is not written and is listed in ``summary.failed`` with its reason; the
    other takes are still tracked and written.

    ``executor`` (:class:`liplab.parallel.Executor` on a cluster): the identities are fitted first,
    one task per subject (each writes its subject.usda under the subject folder's lock), then
    every take is tracked as its own task (:func:`track_take_task`, longest takes first). A task
    that still fails after its retries is listed in ``summary.failed`` with its take and frame
    range; the other takes finish. Results are identical to the in-process run.
    """
    from liplab.dataset import Dataset

    st = settings or TrackerSettings()
    model_arg = model                 # what the workers load (a path, None, or the model itself)
    ds = Dataset.open(root)
    if model is None:
        model = FaceModel.for_dataset(ds.root)
    elif not isinstance(model, FaceModel):
        model = FaceModel.load(model)
    get_source(landmarks)  # an unknown landmark source fails here, before any work
    subj_names = select_names(ds.subjects(), subjects, "subject(s)", f"dataset {ds.root}")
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
    # the identities first (one task per subject), then one task per take: in-process or on a cluster
    from liplab.parallel import Executor

    task_model = str(Path(model_arg).resolve()) if isinstance(model_arg, (str, os.PathLike)) else model_arg
    return _track_on_executor(executor or Executor(), ds, plan, model, task_model, landmarks, camera, st,
                              identity_frames, overwrite)


# ------------------------------------------------------------------------------ tasks (executor)
def _identity_line(subj, ident: dict) -> str:
    return (f"{subj.dir / 'subject.usda'}: /Subject/{IDENTITY_GROUP} identity (alpha, scale "
            f"{ident['scale']:.4g} cm/unit) fitted on {ident['frames']} frame(s), median landmark "
            f"distance {ident['residual']:.2f}% of the inter-ocular distance")


def _take_line(r: dict, n_vertices: int) -> str:
    extra = ""
    if r["untracked"]:
        reasons = r["reasons"]
        first = sorted(reasons)[:5]
        extra = (f"; {r['untracked']} untracked frame(s) hold the previous shape "
                 f"(frames {', '.join(map(str, first))}{' ...' if r['untracked'] > 5 else ''}: "
                 f"{reasons[first[0]]})")
    return (f"{r['path']}: /Take/{COARSE} ({r['frames']} frames, {n_vertices} vertices, pose, weights, tracked) "
            f"at {r['fps']:.0f} frames/s{extra}")


def _task_model(root: str, model) -> FaceModel:
    """The tracker model of a task: ``model`` itself, or loaded (once per worker process) from a file
    or the dataset's ``tracker/model.npz`` (None)."""
    if isinstance(model, FaceModel):
        return model
    path = Path(root) / "tracker" / "model.npz" if model is None else Path(model)
    if model is None and not path.is_file():
        return FaceModel.for_dataset(root)          # its error message
    st = path.stat()
    return _load_model_cached(str(path), st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=4)
def _load_model_cached(path: str, _mtime_ns: int, _size: int) -> FaceModel:
    return FaceModel.load(path)


def identity_task(root: str, subject: str, model, landmarks, camera: str, settings: TrackerSettings,
                  identity_frames: int) -> dict:
    """Worker task: fit (or reuse) one subject's identity; written once to its subject.usda (under the
    subject folder's lock). ``model``: a FaceModel, a model file or None (the dataset's). Returns the
    identity as small arrays and whether it was fitted now."""
    from liplab.dataset import Dataset

    subj = Dataset.open(root).subject(subject)
    ident, fitted = subject_identity(subj, _task_model(root, model), get_source(landmarks), camera, settings,
                                     identity_frames=identity_frames)
    return {"subject": subject, "alpha": np.asarray(ident.alpha, np.float64), "scale": float(ident.scale),
            "residual": float(ident.residual), "frames": int(ident.frames), "fitted": bool(fitted)}


def track_take_task(root: str, subject: str, take: str, model, landmarks, camera: str, settings: TrackerSettings,
                    identity: dict, overwrite: bool) -> dict:
    """Worker task: track one take with a fixed identity (from :func:`identity_task`) and write it
    atomically (:func:`write_track`). A take with no trackable frame is not written: the result then
    holds ``failed`` (its reason), as :func:`track_dataset` reports it in-process."""
    from liplab.dataset import Dataset

    m = _task_model(root, model)
    source = get_source(landmarks)
    tk = Dataset.open(root).subject(subject).take(take)
    ident = Identity(alpha=np.asarray(identity["alpha"], np.float64), scale=float(identity["scale"]),
                     residual=float(identity["residual"]), frames=int(identity["frames"]))
    try:
        tr, lm = track_take(tk, m, ident, source, camera, settings)
    except InputError as err:
        return {"subject": subject, "take": take, "failed": str(err)}
    path = write_track(tk, m, ident, tr, lm, source_name=source.name, settings=settings, overwrite=overwrite)
    F = len(tr.tracked)
    return {"subject": subject, "take": take, "path": str(path), "frames": F, "untracked": int(tr.n_untracked),
            "fps": F / max(tr.seconds, 1e-9), "reasons": dict(tr.reasons)}


def _track_on_executor(executor, ds, plan, model: FaceModel, task_model, landmarks, camera: str,
                       st: TrackerSettings, identity_frames: int, overwrite: bool) -> TrackSummary:
    from liplab.parallel import Task, remove_stale_temporaries

    root = str(ds.root)
    out = TrackSummary()
    subjects = list(dict.fromkeys(subj.name for subj, _ in plan))
    by_name = {subj.name: subj for subj, _ in plan}
    with executor:
        # the workers load the model themselves (no scattered data: a killed worker loses nothing)
        m = task_model
        tasks = []
        for s in subjects:
            n = by_name[s].take(REFERENCE_TAKE).num_frames
            tasks.append(Task(identity_task, (root, s, m, landmarks, camera, st, identity_frames),
                              f"{s}/{REFERENCE_TAKE} frames 0-{max(n - 1, 0)} (identity)"))
        ids, id_failed = executor.run_collect(tasks, desc="track identity")
        identities = {r["subject"]: r for r in ids if r is not None}
        out.failed.extend(id_failed)
        todo = [(subj, name, subj.take(name).num_frames) for subj, name in plan if subj.name in identities]
        order = sorted(range(len(todo)), key=lambda i: -todo[i][2])   # longest takes first
        tasks = [Task(track_take_task, (root, todo[i][0].name, todo[i][1], m, landmarks, camera, st,
                                        identities[todo[i][0].name], overwrite),
                      f"{todo[i][0].name}/{todo[i][1]} frames 0-{max(todo[i][2] - 1, 0)}") for i in order]
        res, take_failed = executor.run_collect(tasks, desc="track")
    for s in subjects:
        remove_stale_temporaries(ds.root / s)         # left by a worker killed while writing
    results = {(todo[i][0].name, todo[i][1]): r for i, r in zip(order, res) if r is not None}
    seen = set()
    for subj, name in plan:
        if subj.name not in identities:
            continue
        if subj.name not in seen:
            seen.add(subj.name)
            if identities[subj.name]["fitted"]:
                out.lines.append(_identity_line(subj, identities[subj.name]))
        r = results.get((subj.name, name))
        if r is None:
            continue
        if "failed" in r:
            out.failed.append(f"{subj.name}/{name}: {r['failed']}")
            continue
        out.results.append(TakeResult(subj.name, name, Path(r["path"]), r["frames"], r["untracked"], r["fps"],
                                      r["reasons"]))
        out.lines.append(_take_line(r, model.n_vertices))
    out.failed.extend(take_failed)
    return out
