"""The head-rotation study's test set (:mod:`liplab.evaluation.rotation`): a derived dataset of the
selected subjects' test frames filmed again outdoor-like with the head turned by known angles
(:mod:`liplab.synth.rotated`), contour detection and the coarse tracker run on every take.

Kept apart from the protocol's reporting code so that the set is rebuilt only when *its* code (this
module, the filming, contour detection and tracking), the dataset or the set's parameters change.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import sys
from pathlib import Path

import numpy as np

from liplab.errors import InputError
from liplab.evaluation.registry import ProtocolSkipped
from liplab.log import log

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

DEFAULT_ANGLES = [-40, -20, 0, 20, 40]
#: the code the derived test set depends on (rebuilt when any of it changes)
SET_CODE = ("liplab.evaluation.rotation_set", "liplab.synth.rotated", "liplab.contours.run", "liplab.tracking.run")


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
