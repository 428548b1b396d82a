"""Head rotation (`liplab evaluate rotation`; issue 18 item 4): the error of Ours with and without
rotation compensation as the head turns away from the camera (yaw and pitch, 0 to ±40°).

The paper's contour features are not rotation invariant (its stated limitation, §3.2.2/§8);
``rotation_compensation`` measures them in the tracker's model space with the tracked head rotation
undone (:func:`liplab.features.rotation_compensated_distances`). This protocol measures what that
buys, with the honest metric (true correspondence).

**The test set.** For each selected subject, a fixed set of frames of its first test take (the
world's true expression controls and head motion, ``truth/<take>.npz``) is filmed again, outdoor-like
(a handheld phone camera, outdoor lighting, phone sensor noise, the outdoor landmark detector), once per
angle: the head turned by a known yaw or pitch about the head centre. Every angle of a subject uses
the same camera, lighting and noise realizations, so the angles differ by the rotation only. The
takes go to a derived dataset owned by the protocol (``<models>/rotation/<key>/``, rebuilt when the
world's code, the dataset or the protocol's parameters change); the dataset's own takes are never
touched. The test-time stages then run on them as on any test video: contour detection with the
dataset's trained detectors (the outdoor lighting's), the coarse tracker with the subject's tracker
identity, and the correction.

**The models.** Ours (MS) without rotation compensation — the model of Table 1 — and Ours (MS) with
rotation compensation, trained on the same training takes (same λ/σ search); nothing is chosen on
these frames.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from liplab.errors import InputError
from liplab.evaluation.registry import ProtocolSkipped, protocol
from liplab.evaluation.tables import check_subjects, md_table, ordering_checks, summary_table
from liplab.log import log

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

METHODS = {"base": "Base (tracker)", "ms": "Ours (MS), no rotation compensation",
           "ms_rc": "Ours (MS), rotation compensation"}
DEFAULT_ANGLES = [-40, -20, 0, 20, 40]
#: the code the derived test set depends on (rebuilt when any of it changes)
SET_CODE = ("liplab.evaluation.rotation", "liplab.synth.rotated", "liplab.contours.run", "liplab.tracking.run")


def take_name(axis: str, angle: float) -> str:
    a = int(round(angle))
    return "rot_front" if a == 0 else f"rot_{axis}_{'p' if a > 0 else 'm'}{abs(a):02d}"


def sweep(axes, angles) -> list[tuple[str, str, int]]:
    """(take name, axis, angle) of the test set: the frontal take once, then each axis and non-zero angle."""
    out = [(take_name("yaw", 0), "none", 0)] if 0 in angles else []
    for ax in axes:
        out += [(take_name(ax, a), ax, int(a)) for a in angles if a != 0]
    return out


def _source(ds, subject: str, take: str, n_frames: int):
    """Frames (evenly spaced), controls, head poses and categories of a take's truth."""
    p = Path(ds.root) / subject / "truth" / f"{take}.npz"
    if not p.is_file():
        raise ProtocolSkipped(f"no truth for {subject}/{take} ({p}): the rotation study re-films a synthetic take")
    with np.load(p, allow_pickle=False) as z:
        C, poses, cats = z["controls"].astype(np.float64), z["head_pose"].astype(np.float64), list(z["categories"])
    n = len(C)
    idx = np.unique(np.round(np.linspace(0, n - 1, min(int(n_frames), n))).astype(int))
    return idx, C[idx], poses[idx], [str(cats[i]) for i in idx]


def set_key(ds, proto, subjects, sources, detectors: Path) -> str:
    from liplab.codekeys import code_key
    from liplab.evaluation.experiments import dataset_key

    params = {k: proto.get(k) for k in ("frames", "angles", "axes", "lighting")}
    src = {s: [t, [int(i) for i in v[0]]] for s, (t, v) in sources.items()}     # take and frame indices
    return hashlib.sha256(json.dumps([dataset_key(ds), params, subjects, src, code_key(*SET_CODE),
                                      (Path(detectors) / "detectors.json").read_text()],
                                     sort_keys=True, default=str).encode()).hexdigest()[:16]


def film_task(root: str, src_root: str, recipe_file: str, profile: str, subject: str, name: str, axis: str,
              angle: int, src_take: str, n_frames: int, light: str, stream: list, detectors: str) -> dict | None:
    """Worker task: film one rotated take into the derived dataset ``root``, detect its contours and track
    it (the tracker's default settings, the subject's tracker identity). Returns None, or what failed."""
    from liplab.contours.run import detect_take
    from liplab.dataset import Dataset
    from liplab.face_model import FaceModel
    from liplab.synth.recipe import parse_recipe
    from liplab.synth.rotated import film_take, head_rotation, outdoor_camera
    from liplab.tracking.fit import Identity, TrackerSettings
    from liplab.tracking.landmarks import get_source
    from liplab.tracking.run import track_take, write_track

    src = Dataset.open(src_root)
    rec = parse_recipe(tomllib.loads(Path(recipe_file).read_text()), profile)
    _, C, poses, cats = _source(src, subject, src_take, n_frames)
    cam = outdoor_camera(rec, tuple(stream))         # one camera, light and noise stream per subject
    dds = Dataset.open(root)
    log(f"rotation: filming {subject}/{name} ({axis} {angle:+d}°, {len(C)} frames of {src_take}, {light})")
    tk = dds.subject(subject).create_take(name, fps=rec.fps, overwrite=True)
    rot = poses if angle == 0 else poses @ head_rotation(axis, angle)
    film_take(recipe_file, profile, subject, tk, C, rot, cats, cam, light, tuple(stream))
    detect_take(root, detectors, subject, name, "mono", None, True)
    tk = dds.subject(subject).take(name)
    model = FaceModel.for_dataset(root)
    arr = src.subject(subject).read_arrays("tracker")
    ident = Identity(alpha=np.asarray(arr["alpha"], float), scale=float(arr["scale"]))
    source, st = get_source("synthetic"), TrackerSettings()     # the tracker's defaults, as on any test video
    try:
        tr, lm = track_take(tk, model, ident, source, "mono", st)
    except InputError as why:       # the tracker lost the face in every frame: reported, not hidden
        log(f"rotation: {subject}/{name}: not tracked ({why})")
        return {"subject": subject, "take": name, "axis": axis, "angle": angle, "why": str(why)[:200]}
    write_track(tk, model, ident, tr, lm, source_name=source.name, settings=st, overwrite=True)
    return None


def build_set(ds, exp, subjects: list[str], sources: dict, proto, *, detectors=None) -> Path:
    """The derived dataset of rotated takes (built once per key; reused when complete): one
    :func:`film_task` per take on the experiment's executor. ``sources``: subject -> (take,
    :func:`_source` of it); ``detectors``: the trained contour detectors (default: the dataset's)."""
    from liplab.dataset import Dataset
    from liplab.dataset.manifest import Manifest, SubjectEntry, TakeEntry
    from liplab.parallel import Executor, Task
    from liplab.synth.recipe import parse_recipe

    detectors = Path(detectors or Path(ds.root) / "detectors").resolve()
    key = set_key(ds, proto, subjects, sources, detectors)
    root = (Path(exp.models_dir) / "rotation" / key).resolve()
    if (root / "complete.json").is_file():
        return root
    if root.parent.is_dir():         # earlier sets (other code, data or parameters) are stale: only one is kept
        for old in root.parent.iterdir():
            if old.name.split(".")[0] != key:
                shutil.rmtree(old) if old.is_dir() else old.unlink()
    if root.exists():
        shutil.rmtree(root)
    root.parent.mkdir(parents=True, exist_ok=True)
    profile = ds.provenance.get("profile", "default")
    recipe_file = root.parent / f"{key}.recipe.toml"
    recipe_file.write_text(ds.recipe_text)
    rec = parse_recipe(tomllib.loads(ds.recipe_text), profile)
    lights = list(proto.get("lighting", rec.conditions["outdoor"].get("lighting", ["outdoor_sun"])))
    angles = [int(a) for a in proto.get("angles", DEFAULT_ANGLES)]
    axes = list(proto.get("axes", ["yaw", "pitch"]))
    plan = sweep(axes, angles)
    dds = Dataset.create(root, recipe_text=ds.recipe_text, provenance={**ds.provenance, "derived": "rotation"})
    (root / "tracker").mkdir()
    shutil.copy2(Path(ds.root) / "tracker" / "model.npz", root / "tracker" / "model.npz")
    if (Path(ds.root) / "truth" / "correspondence.npz").is_file():
        (root / "truth").mkdir()
        shutil.copy2(Path(ds.root) / "truth" / "correspondence.npz", root / "truth" / "correspondence.npz")
    tasks, takes = [], {}
    for si, s in enumerate(subjects):
        src_take, (idx, _, _, _) = sources[s]
        dds.add_subject(s)
        stream = [list(rec.subjects).index(s), 18, 4]
        light = lights[si % len(lights)]
        for name, axis, angle in plan:
            takes[(s, name)] = TakeEntry("test", light)
            tasks.append(Task(film_task, (str(root), str(Path(ds.root).resolve()), str(recipe_file), profile, s, name,
                                          axis, int(angle), src_take, len(idx), light, stream, str(detectors)),
                              f"{s}/{name} 0-{len(idx) - 1}"))
    ex = getattr(exp, "executor", None) or Executor()
    with ex:
        failed = [r for r in ex.run(tasks, desc="rotation set") if r]
    dds.set_manifest(Manifest({s: SubjectEntry(False) for s in subjects}, takes))
    (root / "complete.json").write_text(json.dumps({"key": key, "subjects": subjects, "takes": [p[0] for p in plan],
                                                    "angles": angles, "axes": axes, "untracked_takes": failed}))
    return root


def errors_task(root: str, src_root: str, models_dir: str, subject: str, name: str, specs: dict, axes: list,
                axis: str, angle: int, src_take: str) -> pd.DataFrame | None:
    """Worker task: per-frame errors (every metric) of Base and the corrected meshes of ``specs`` (label ->
    ModelSpec, loaded from the model cache) on one rotated take; None when the tracker lost every frame."""
    from liplab.correction import load_subject_context
    from liplab.dataset import Dataset
    from liplab.evaluation.experiments import Experiment, dataset_key, frame_errors

    dexp = Experiment(Dataset.open(root), models_dir=Path(models_dir))
    if dexp.ds_key != dataset_key(Dataset.open(src_root)):
        raise InputError(f"{root}: the derived set's provenance does not match its source dataset's")
    tk = dexp.ds.subject(subject).take(name)
    if "Coarse" not in tk.meshes():
        return None
    # the subject's context (tracker identity, §4.1 correspondence) is the source dataset's
    dexp.contexts[subject] = load_subject_context(Dataset.open(src_root).subject(subject), dexp.model)
    meshes = {"base": tk.read_mesh("Coarse").astype(np.float64)}
    for label, spec in specs.items():
        meshes[label] = dexp.corrected(spec, subject, name)
    e = frame_errors(dexp, subject, name, meshes, surface=True)
    # the frontal take is angle 0 of every axis
    return pd.concat([e.assign(axis=ax, angle=int(angle), source=src_take)
                      for ax in ([axis] if axis != "none" else axes)], ignore_index=True)


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Angle (degrees) of rotations (..., 3, 3), given as rotations or similarities (scale divided out)."""
    R = R / np.cbrt(np.linalg.det(R))[..., None, None]
    c = (np.trace(R, axis1=-2, axis2=-1) - 1) / 2
    return np.degrees(np.arccos(np.clip(c, -1, 1)))


@protocol("rotation", "subjects", "frames", "angles", "axes", "lighting")
def run_rotation(proto, ds, exp):
    from liplab.dataset import Dataset
    from liplab.evaluation.experiments import ModelSpec, role_takes, standard_specs, train_subjects
    from liplab.parallel import Executor, Task

    if not ds.recipe_text:
        raise ProtocolSkipped(f"{ds.root} was not generated by `liplab synth`: the rotation study re-films the "
                              "synthetic world's takes with the head turned")
    if not (Path(ds.root) / "detectors" / "detectors.json").is_file():
        raise ProtocolSkipped(f"{ds.root} has no trained contour detectors (run `liplab contours train`)")
    subs = train_subjects(ds)
    subjects = list(proto.get("subjects") or subs[:2])
    check_subjects(ds, subjects, "subjects")
    sources = {}
    for s in subjects:
        tests = role_takes(ds, "test", [s])
        if not tests:
            raise InputError(f"rotation: subject {s} has no test take to re-film")
        t = tests[0][1]
        sources[s] = (t, _source(ds, s, t, int(proto.get("frames", 20))))
    specs = standard_specs(ds)
    models = {"ms": specs["ms"], "ms_rc": ModelSpec(specs["ms"].name + "_rc", "rbf", "combined", tuple(subs),
                                                     rotation_compensation=True)}
    for spec in models.values():
        exp.get_model(spec)           # trained (or loaded) on the dataset's training takes
    root = build_set(ds, exp, subjects, {s: (sources[s][0], sources[s][1]) for s in subjects}, proto)
    dds = Dataset.open(root)
    axes = list(proto.get("axes", ["yaw", "pitch"]))
    angles = [int(a) for a in proto.get("angles", DEFAULT_ANGLES)]
    tasks, poses, counts = [], [], []
    for s in subjects:
        front = None
        ft = dds.subject(s).take(take_name("yaw", 0)) if 0 in angles else None
        if ft is not None and "Coarse" in ft.meshes():
            front = ft.read_frame_data("Tracker/Coarse", "pose")
        for name, axis, angle in sweep(axes, angles):
            tk = dds.subject(s).take(name)
            n_f = tk.num_frames
            tracked = (tk.read_frame_data("Tracker/Coarse", "tracked").astype(bool).reshape(-1)
                       if "Coarse" in tk.meshes() else np.zeros(n_f, bool))
            for ax in ([axis] if axis != "none" else axes):
                counts.append({"subject": s, "axis": ax, "angle": angle, "frames": n_f,
                               "tracked": int(tracked.sum())})
            if not tracked.any():
                poses.append({"subject": s, "axis": axis, "angle": angle, "frames": 0, "tracked_angle_deg": np.nan})
                continue
            tasks.append(Task(errors_task, (str(root), str(Path(ds.root).resolve()),
                                            str(Path(exp.models_dir).resolve()), s, name, dict(models), axes, axis,
                                            int(angle), sources[s][0]), f"{s}/{name} 0-{n_f - 1}"))
            if front is not None:
                P = tk.read_frame_data("Tracker/Coarse", "pose").astype(np.float64)
                Rrel = P[:, :3, :3] @ np.swapaxes(front[:, :3, :3], -1, -2)
                poses.append({"subject": s, "axis": axis, "angle": angle, "frames": int(tracked.sum()),
                              "tracked_angle_deg": round(float(np.nanmedian(rotation_angle_deg(Rrel[tracked]))), 2)})
    ex = getattr(exp, "executor", None) or Executor()
    with ex:
        frames = [e for e in ex.run(tasks, desc="rotation errors") if e is not None]
    if not frames:
        raise ProtocolSkipped("the tracker lost every re-filmed frame at every angle")
    err = pd.concat(frames, ignore_index=True)
    err_u = err.drop_duplicates(["subject", "take", "frame", "method"])     # each frame once (the frontal take)
    methods = list(METHODS)
    rows = []
    for (ax, ang), g in err.groupby(["axis", "angle"]):
        t = summary_table(g, methods)
        rows.append(t.assign(axis=ax, angle=int(ang)))
    by = pd.concat(rows, ignore_index=True)
    wide = by.pivot_table(index=["axis", "angle"], columns="method", values="mean_cm").reset_index()
    wide = wide[["axis", "angle"] + [m for m in methods if m in wide]].round(4)
    cnt = pd.DataFrame(counts).groupby(["axis", "angle"])[["frames", "tracked"]].sum().reset_index()
    wide = cnt.merge(wide, on=["axis", "angle"], how="left")
    for m in ("ms", "ms_rc"):
        if m in wide and "base" in wide:
            wide[f"{m}_vs_base_pct"] = (100 * (wide["base"] - wide[m]) / wide["base"]).round(1)
    if "ms" in wide and "ms_rc" in wide:
        wide["rc_gain_cm"] = (wide["ms"] - wide["ms_rc"]).round(4)      # > 0: rotation compensation helps
    overall = summary_table(err_u, methods)
    overall.insert(1, "label", [METHODS[m] for m in overall["method"]])
    wide_angle = err_u[err_u["angle"].abs() >= 30]
    checks = ordering_checks(err_u, [("ms_rc", "<", "ms"), ("ms", "<", "base"), ("ms_rc", "<", "base")])
    checks_wide = ordering_checks(wide_angle, [("ms_rc", "<", "ms"), ("ms", "<", "base"), ("ms_rc", "<", "base")]) \
        if len(wide_angle) else None
    pose_t = pd.DataFrame(poses)
    md = [f"Subjects {', '.join(subjects)}; per subject {len(sources[subjects[0]][1][0])} frames of its test take "
          f"(`{sources[subjects[0]][0]}`), filmed outdoor-like at every angle ({', '.join(f'{a:+d}°' for a in angles)}; "
          f"axes {', '.join(axes)}). The frontal take (0°) is shared by both axes.", "",
          "## Error vs head angle (mean cm, primary metric)", "", md_table(wide), "",
          "`frames`: re-filmed frames at that angle (all subjects); `tracked`: those the coarse tracker (default "
          "settings) tracked — errors are over tracked frames; an angle with none tracked has no error. "
          "`rc_gain_cm`: Ours without minus Ours with rotation compensation (positive: the compensation helps).", "",
          "Figure: `rotation.png` (error vs angle, per axis; drawn by the figures stage of `make reproduce`).", "",
          "## All rotated frames (each frame once)", "",
          md_table(overall[["method", "label", "frames", "mean_cm", "ci95_lo_cm", "ci95_hi_cm", "true_mean_cm",
                            "surface_mean_cm", "registration_mean_cm"]]), "",
          "## Orderings (paired bootstrap, primary metric)", "", md_table(checks), ""]
    if checks_wide is not None:
        md += ["## Orderings at |angle| ≥ 30°", "", md_table(checks_wide), ""]
    if len(pose_t):
        md += ["## The tracker's head rotation against the known one", "",
               "Median angle of the tracked pose relative to the frontal take's, per rotated take (it should be "
               "close to |angle|): the rotation really reached the tracker.", "", md_table(pose_t), ""]
    by_all = by[["axis", "angle", "method", "frames", "mean_cm", "std_cm", "ci95_lo_cm", "ci95_hi_cm", "true_mean_cm",
                 "surface_mean_cm", "registration_mean_cm"]]
    md += ["## Per angle, every metric", "", md_table(by_all), "", proto.get("paper_note", "")]
    table = pd.concat([by_all.assign(section="angle"), overall.assign(section="all"),
                       pose_t.assign(section="tracked pose")], ignore_index=True)
    return "\n".join(md), table, err
