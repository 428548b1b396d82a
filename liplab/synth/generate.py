"""Generate a synthetic capture dataset from a recipe (`liplab synth RECIPE --out DIR`).

What is written (everything through :mod:`liplab.dataset`, atomically; the whole dataset is built in
a temporary folder beside ``DIR`` and moved into place at the end, so an interrupted run leaves
nothing half-written and an existing dataset is only replaced with ``overwrite``)::

    DIR/dataset.usda                         recipe text, seed, profile, provenance, stage timings
    DIR/tracker/model.npz                    the coarse tracker's linear model (75 blendshapes)
    DIR/truth/correspondence.npz             true embedding of tracker vertices on the HQ topology
    DIR/<S>/subject.usda                     reference (neutral, un-tattooed, mouth slightly open) HQ mesh,
                                             68 3D landmarks, mouth-region mask
    DIR/<S>/<take>.usdc                      GroundTruth H_f, cameras (10 studio + mono, or a phone),
                                             mono frames, 68 detected landmarks per frame, categories
    DIR/<S>/frames/<cam>/<take>_<frame>.png  images (studio frames carry the lip tattoo)
    DIR/<S>/labels/<take>.json               true lip contour polylines of the mono frames (labels)
    DIR/<S>/truth/<take>.npz                 controls, head poses, categories (evaluation only)
    DIR/<S>/truth/clean|labels/<cam>/...png  un-tattooed frames (inpainting truth), label maps

The ``truth`` folders are evaluation-only: no pipeline stage reads them.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from liplab import __version__
from liplab.errors import InputError
from liplab.io_utils import atomic_write_text, path_lock
from liplab.log import log, progress
from liplab.synth import face as fm
from liplab.synth import performance as pf
from liplab.synth import tracker_model as tm
from liplab.synth.recipe import Recipe, TakeSpec, load_recipe

REFERENCE_CONTROLS = {"jaw_open": 0.12}        # the reference capture: neutral, mouth slightly open
MONO = "mono"
MOUTH_TARGET = np.array([0.0, 0.0, 0.6])      # face space: the lips (look-at of the lip cameras)
FACE_TARGET = np.array([0.0, 1.2, 0.0])       # face space: look-at of the face cameras and the mono camera
TEX_SIZE = {"quick": (512, 1024), "default": (1024, 2048), "paper": (1024, 2048)}
CHUNK = 12                                    # frames evaluated per batch (memory)


@dataclass
class World:
    """What every take of a subject shares (built once per subject)."""

    recipe: Recipe
    hq: fm.Topology
    hq_labels: np.ndarray
    hq_specular: np.ndarray
    landmark_params: np.ndarray
    tracker: tm.TrackerModel


class Timer:
    def __init__(self):
        self.seconds: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0


def _rng(recipe: Recipe, *stream: int) -> np.random.Generator:
    """Independent, reproducible stream per (subject, take, purpose)."""
    return np.random.default_rng([recipe.seed, *stream])


def lip_weight_texture(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(Ht, Wt) lip weight (1 on vermilion and visible mucosa, soft vermilion border) and the
    vermilion-only mask for tattoos, in the face's (u, t) texture space (u right, t = v up)."""
    from liplab.render.texture import uv_grid

    uv = uv_grid(*shape)
    s = uv[..., 1] / fm.T_MOUTH
    border = 1.0 - np.clip((s - (fm.S_BORDER - 0.006)) / 0.012, 0, 1)
    weight = border * (s >= 0).astype(np.float32)
    vermilion = ((s > fm.S_INNER + 0.02) & (s < fm.S_BORDER - 0.015)).astype(np.float32)
    return weight.astype(np.float32), vermilion


def subject_textures(recipe: Recipe, si: int, ident: fm.Identity, tattoo_style: str):
    """Clean and tattooed albedo textures (Ht, Wt, 3) of one subject."""
    from liplab.synth.texture import apply_tattoo, skin_lip_albedo, tattoo_pattern

    shape = TEX_SIZE[recipe.sizes["hq_resolution"]]
    weight, vermilion = lip_weight_texture(shape)
    rng = _rng(recipe, si, 9, 0)
    clean = skin_lip_albedo(weight, ident.skin_rgb, ident.lip_rgb, rng, lip_contrast=ident.lip_contrast)
    alpha = tattoo_pattern(vermilion, _rng(recipe, si, 9, 1), style=tattoo_style)
    return clean, apply_tattoo(clean, alpha)


def scene_mesh(world: World, P_face: np.ndarray, props: list, pose: np.ndarray):
    """RenderMesh of one frame: the HQ face plus props, posed into the world."""
    from liplab.render.labels import LABELS
    from liplab.render import RenderMesh

    Vs, Fs, Ls, UVs, Ss = [P_face], [world.hq.faces], [world.hq_labels], [world.hq.corner_uv], [world.hq_specular]
    off = P_face.shape[0]
    for V, F, lab in props:
        Vs.append(V)
        Fs.append(F + off)
        Ls.append(np.full(len(F), LABELS[lab], np.uint8))
        UVs.append(np.zeros((len(F), 3, 2), np.float32))
        Ss.append(np.full(len(V), 0.6 if lab in ("teeth", "eye") else 0.3, np.float32))
        off += V.shape[0]
    V = apply_pose(pose, np.concatenate(Vs))
    return RenderMesh(V=V, F=np.concatenate(Fs), uv=np.concatenate(UVs), face_labels=np.concatenate(Ls),
                      specular=np.concatenate(Ss))


def apply_pose(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform (or a batch (B, 4, 4)) to points (..., N, 3)."""
    return X @ T[..., :3, :3].swapaxes(-1, -2) + T[..., None, :3, 3]


def cameras_for(recipe: Recipe, spec: TakeSpec, rng: np.random.Generator) -> dict:
    from liplab.synth.rig import phone_camera, studio_rig

    if spec.condition == "outdoor":
        w, h = recipe.sizes["mono_size"]
        size = (int(w * 0.75), int(h * 0.75))
        cam = phone_camera(FACE_TARGET, rng, size=size, name=MONO)
        return {MONO: cam}
    return studio_rig(MOUTH_TARGET, face_target=FACE_TARGET, distance=60.0,
                      mono_size=tuple(recipe.sizes["mono_size"]), mono_field_cm=20.0)


def _write_png(path: Path, img: np.ndarray) -> Path:
    from liplab.dataset.images import write_image

    path.parent.mkdir(parents=True, exist_ok=True)
    write_image(path, img)
    return path


def _write_label_png(path: Path, labels: np.ndarray) -> Path:
    """Single-channel uint8 label map (values of :data:`liplab.render.labels.LABELS`), atomic."""
    import cv2

    from liplab.io_utils import atomic_path

    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), labels.astype(np.uint8)):
            raise InputError(f"could not write {path}")
    return path


def generate_take(world: World, subject_dir: Path, take, spec: TakeSpec, ident: fm.Identity, textures, timer: Timer,
                  si: int) -> dict:
    """Build one take: performance, geometry, renders, landmarks; write frames and the take layer."""
    from liplab.synth.landmarks import LandmarkDetector
    from liplab.render.lighting import lighting_preset
    from liplab.render import DEFAULT_LABEL_ALBEDO, contours_from_labels, render
    from liplab.synth.rig import SENSORS

    rec = world.recipe
    cond = rec.conditions[spec.condition]
    rng_perf = _rng(rec, *spec.seed, 0)
    with timer.stage("performance"):
        if spec.kind == "reference":
            C = fm.controls(**REFERENCE_CONTROLS)[None]
            cats = ["neutral"]
            poses = np.eye(4)[None]
        else:
            # training takes are directed (the rolling take walks through every roll kind, so no subject's
            # training misses one); test and outdoor takes are short unscripted mixtures: one or two
            # key poses per phenomenon
            pace = {"scripted": True} if spec.kind == "train" else {"poses": (1, 3), "hold": (3, 7), "trans": (4, 7)}
            C, cats = pf.performance(spec.families, spec.n_frames, rng_perf, **pace)
            poses = pf.head_motion(len(C), _rng(rec, *spec.seed, 1), rot_deg=float(cond.get("head_rot_deg", 4.0)),
                                   trans_cm=float(cond.get("head_trans_cm", 0.8)))
    n = len(C)
    cams = cameras_for(rec, spec, _rng(rec, *spec.seed, 2))
    lighting = lighting_preset(spec.lighting, _rng(rec, *spec.seed, 3))
    # Only training takes carry the tattoo (it serves the HQ tracking of the studio capture): a test or
    # outdoor take is filmed as a real test video would be, so no test-time stage needs its truth.
    tattoo = bool(cond.get("tattoo", spec.condition == "studio")) and spec.kind == "train"
    clean_tex, tattoo_tex = textures
    sensor = SENSORS["phone" if spec.condition == "outdoor" else "studio"]
    # A real 68-point detector is off by 3-5% of the inter-ocular distance (~210 px here; normalized
    # mean errors of good detectors on 300-W): ~2.5 px of frame-to-frame jitter and a slowly drifting
    # per-landmark bias of up to ~10 px (the phone frames outdoors are smaller: the same pixels are
    # a larger error there), and on expressive mouths a pull toward the mean (neutral) shape.
    detector = LandmarkDetector(_rng(rec, *spec.seed, 4), n, sigma_px=2.5 if spec.condition == "studio" else 3.0,
                                drift_px=10.0, dropout=0.0 if spec.condition == "studio" else 0.02, mean_bias=0.3)
    L3_neutral = fm.evaluate_points(ident, np.zeros((1, fm.N_CONTROLS)), world.landmark_params)[0]
    render_rng = _rng(rec, *spec.seed, 5)
    render_cams = list(cams) if (spec.kind == "reference" and rec.sizes["rig_images"]) else [MONO]
    # The reference capture's 68 landmarks are detected in its face views and triangulated by the
    # correspondence stage (no true 3D landmark leaves the world). A 68-point detector needs the whole
    # face, so the lip close-ups get none; on these still studio frames it is off by ~2 px of noise
    # and a per-landmark bias of up to 4 px (~3% of the ~100 px inter-ocular distance of a face view).
    rig_detectors = {c: LandmarkDetector(_rng(rec, *spec.seed, 6, ci), n, sigma_px=2.0, drift_px=4.0)
                     for ci, c in enumerate(render_cams) if c != MONO and c.startswith("face_")}
    rig_landmarks = {c: np.empty((n, 68, 2)) for c in rig_detectors}
    H = np.empty((n, world.hq.n_vertices, 3), np.float32)
    landmarks = np.empty((n, 68, 2))
    assets = {c: [] for c in render_cams}
    contour_labels = {}
    name = spec.name
    for start in progress(range(0, n, CHUNK), desc=f"synth {spec.subject}/{name}", total=-(-n // CHUNK),
                          unit="chunk"):
        sl = slice(start, min(n, start + CHUNK))
        with timer.stage("geometry"):
            P = fm.evaluate(ident, C[sl], world.hq)
            props = fm.props(ident, C[sl])
            L3 = fm.evaluate_points(ident, C[sl], world.landmark_params)
            H[sl] = apply_pose(poses[sl], P)
            L3 = apply_pose(poses[sl], L3)
        for k in range(P.shape[0]):
            f = start + k
            mesh = scene_mesh(world, P[k], [(V[k], F, lab) for V, F, lab in props], poses[f])
            for cam_name in render_cams:
                cam = cams[cam_name]
                with timer.stage("render"):
                    res = render(mesh, tattoo_tex if tattoo else clean_tex, cam, lighting,
                                 clean_albedo_tex=clean_tex if tattoo else None, label_albedo=DEFAULT_LABEL_ALBEDO,
                                 rng=render_rng, **sensor)
                with timer.stage("write"):
                    stem = f"{name}_{f:05d}.png"
                    assets[cam_name].append(_write_png(subject_dir / "frames" / cam_name / stem, res.image))
                    if cam_name == MONO:
                        _write_label_png(subject_dir / "truth" / "labels" / cam_name / stem, res.labels)
                        if res.clean is not None:
                            _write_png(subject_dir / "truth" / "clean" / cam_name / stem, res.clean)
                if cam_name in rig_detectors:
                    with timer.stage("landmarks+contours"):
                        rig_landmarks[cam_name][f] = rig_detectors[cam_name].detect(f, cam.project(L3[k]), res.labels)
                if cam_name == MONO:
                    with timer.stage("landmarks+contours"):
                        neutral_px = cams[MONO].project(apply_pose(poses[f], L3_neutral))
                        landmarks[f] = detector.detect(f, cams[MONO].project(L3[k]), res.labels, neutral_px)
                        cont = contours_from_labels(res.labels)
                        contour_labels[str(f)] = {kk: [np.round(p, 3).tolist() for p in v] for kk, v in cont.items()}
    with timer.stage("write"):
        take.write_mesh("GroundTruth", H, world.hq.faces, uv=world.hq.corner_uv)
        for cam in cams.values():
            take.write_camera(cam)
        for cam_name, paths in assets.items():
            take.write_assets(cam_name, "frame", paths)
        take.write_frame_data(f"Capture/Cameras/{MONO}", "landmarks", landmarks.astype(np.float32), allow_nan=True)
        for cam_name, lm in rig_landmarks.items():
            take.write_frame_data(f"Capture/Cameras/{cam_name}", "landmarks", lm.astype(np.float32), allow_nan=True)
        take.set_categories(cats)
        take.write_attribute("", "lighting", spec.lighting)
        take.write_attribute("", "condition", spec.condition)
        take.write_attribute("", "kind", spec.kind)
        take.write_attribute("", "tattooed", bool(tattoo))
        take.save()
        mono = cams[MONO]
        labels_doc = {"camera": MONO, "image_size": [mono.width, mono.height], "take": name,
                      "note": "true lip contour polylines (pixels, x right, y down) from the synthetic world",
                      "frames": contour_labels}
        (subject_dir / "labels").mkdir(exist_ok=True)
        atomic_write_text(subject_dir / "labels" / f"{name}.json", json.dumps(labels_doc))
        truth_dir = subject_dir / "truth"
        truth_dir.mkdir(exist_ok=True)
        from liplab.io_utils import atomic_path

        with atomic_path(truth_dir / f"{name}.npz") as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, controls=C.astype(np.float32), head_pose=poses, categories=np.array(cats),
                         control_names=np.array(fm.CONTROLS), landmarks3d=L3.astype(np.float32) if n == 1 else
                         np.zeros((0, 68, 3), np.float32))
    return {"frames": n, "cameras_rendered": len(render_cams), "tattoo": tattoo, "H_ref": H[0] if n == 1 else None}


def true_correspondence(hq: fm.Topology, tracker_u: np.ndarray, tracker_t: np.ndarray):
    """Embedding (triangle id, barycentrics) of tracker parameter points on the HQ topology (exact)."""
    from scipy.spatial import cKDTree

    F = hq.faces
    u3 = hq.u[F]
    u3 = np.where(u3 - u3[:, :1] > 0.5, u3 - 1.0, np.where(u3 - u3[:, :1] < -0.5, u3 + 1.0, u3))
    t3 = hq.t[F]
    cent = np.stack([u3.mean(1), t3.mean(1)], -1)
    scale = np.array([1.0, 1.0])
    tree = cKDTree(cent * scale)
    q = np.stack([tracker_u, tracker_t], -1)
    tris = np.zeros(len(q), np.int64)
    barys = np.zeros((len(q), 3))
    best = np.full(len(q), -np.inf)
    for shift in (0.0, 1.0, -1.0):
        qq = q + np.array([shift, 0.0])
        _, cand = tree.query(qq * scale, k=12)
        a = np.stack([u3[cand, 0], t3[cand, 0]], -1)
        e1 = np.stack([u3[cand, 1] - u3[cand, 0], t3[cand, 1] - t3[cand, 0]], -1)
        e2 = np.stack([u3[cand, 2] - u3[cand, 0], t3[cand, 2] - t3[cand, 0]], -1)
        d = qq[:, None, :] - a
        det = e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0]
        l1 = (d[..., 0] * e2[..., 1] - d[..., 1] * e2[..., 0]) / det
        l2 = (e1[..., 0] * d[..., 1] - e1[..., 1] * d[..., 0]) / det
        l0 = 1 - l1 - l2
        worst = np.minimum(np.minimum(l0, l1), l2)
        j = np.argmax(worst, axis=1)
        w = worst[np.arange(len(q)), j]
        better = w > best
        best[better] = w[better]
        tris[better] = cand[better, j[better]]
        barys[better] = np.stack([l0, l1, l2], -1)[better, j[better]]
    barys = np.clip(barys, 0, None)
    barys /= barys.sum(1, keepdims=True)
    return tris, barys, best


def _check_out(out: Path, overwrite: bool) -> None:
    if out.exists():
        if not out.is_dir():
            raise InputError(f"{out} exists and is not a folder")
        if any(out.iterdir()):
            if not (out / "dataset.usda").exists():
                raise InputError(f"{out} is not empty and does not hold a liplab dataset; choose another --out")
            if not overwrite:
                raise InputError(f"{out} already holds a dataset (use --overwrite to replace it)")
    if not out.parent.exists():
        try:
            out.parent.mkdir(parents=True)
        except OSError as err:
            raise InputError(f"cannot create {out.parent}: {err.strerror}") from None


def _remove_stale_builds(out: Path) -> None:
    """What killed runs for ``out`` left beside it: half-built datasets ``.NAME.building-PID`` (removed)
    and the previous dataset moved aside for the final swap, ``.NAME.old-PID`` (put back if ``out`` is
    missing, else removed). A running build holds the lock of its folder and is left alone."""
    import glob

    from liplab.io_utils import LockBusy

    def alive(pid: str) -> bool:
        try:
            with path_lock(out.parent / f".{out.name}.building-{pid}", blocking=False):
                return False
        except LockBusy:
            return True

    for old in sorted(out.parent.glob(f".{glob.escape(out.name)}.old-*")):
        pid = old.name.rsplit("-", 1)[1]
        if alive(pid):
            continue
        if not out.exists():
            os.replace(old, out)  # killed between the two renames of the swap: the old dataset comes back
        else:
            shutil.rmtree(old, ignore_errors=True)
    for tmp in sorted(out.parent.glob(f".{glob.escape(out.name)}.building-*")):
        if tmp.is_dir() and not alive(tmp.name.rsplit("-", 1)[1]):
            log(f"removing {tmp} (left by an interrupted liplab synth)")
            shutil.rmtree(tmp, ignore_errors=True)


def _check_space(rec, out: Path) -> None:
    """Refuse before rendering when the frames alone would not fit on the disk of ``out``."""
    w, h = rec.sizes["mono_size"]
    frames = sum(t.n_frames for t in rec.takes)
    need = int(frames * w * h * 3 * 0.5)  # PNG of rendered faces: about half the raw RGB size
    free = shutil.disk_usage(out.parent).free
    if need > free:
        raise InputError(f"the recipe's {frames:,} frames of {w}x{h} need about {need / 1e9:.1f} GB but "
                         f"{out.parent} has {free / 1e9:.1f} GB free")


@functools.lru_cache(maxsize=2)
def _world(recipe_path: str, profile: str) -> World:
    """Per-process cache: topology, labels, landmarks and the tracker model of a recipe profile."""
    rec = load_recipe(recipe_path, profile)
    hq = fm.hq_topology(rec.sizes["hq_resolution"])
    lip = hq.s < fm.S_BORDER
    return World(recipe=rec, hq=hq, hq_labels=hq.face_labels(), hq_specular=np.where(lip, 1.0, 0.12).astype(np.float32),
                 landmark_params=fm.landmark_params(), tracker=tm.build_tracker_model())


@functools.lru_cache(maxsize=2)
def _textures(recipe_path: str, profile: str, subject: str):
    world = _world(recipe_path, profile)
    rec = world.recipe
    si = list(rec.subjects).index(subject)
    return subject_textures(rec, si, rec.subjects[subject].identity, rec.conditions["studio"].get("tattoo_style", "dots"))


def generate_take_task(recipe_path: str, profile: str, root: str, subject: str, take_name: str) -> dict:
    """Worker task: generate one take (and, for the reference take, the subject's reference capture).

    Pure function of the recipe and the take's name; writes only into ``root/subject`` (atomically,
    subject.usda under its folder lock) and returns a small summary with the stage timings.
    """
    from liplab.dataset import Dataset

    world = _world(recipe_path, profile)
    rec = world.recipe
    spec = next(t for t in rec.takes if t.subject == subject and t.name == take_name)
    sub = rec.subjects[subject]
    si = list(rec.subjects).index(subject)
    timer = Timer()
    with timer.stage("textures"):
        textures = _textures(recipe_path, profile, subject)
    subj = Dataset.open(root).subject(subject)
    take = subj.create_take(spec.name, fps=rec.fps, overwrite=True)
    info = generate_take(world, Path(root) / subject, take, spec, sub.identity, textures, timer, si)
    if spec.kind == "reference":
        # no 3D landmarks: the correspondence stage triangulates the reference take's detections
        # (the true ones stay in truth/reference.npz, for evaluation)
        subj.write_reference(info["H_ref"], world.hq.faces, uv=world.hq.corner_uv,
                             mouth_mask=world.hq.mouth_vertices(), extra={"lip_vertices": world.hq.lip_vertices()})
        subj.write_arrays("truth_identity", {
            "shape": sub.identity.as_vector(), "style": np.array([getattr(sub.identity, k) for k in fm.STYLE_PARAMS])})
    return {"frames": info["frames"], "seconds": timer.seconds}


def generate(recipe_path: str | os.PathLike, out: str | os.PathLike, *, profile: str = "default",
             overwrite: bool = False, subjects: list[str] | None = None, executor=None) -> dict:
    """Generate the dataset of a recipe; returns its provenance with frames and seconds per stage.

    ``executor`` (:class:`liplab.parallel.Executor`) runs the per-take tasks; default in-process.
    """
    from liplab.dataset import Dataset
    from liplab.modelio import save_model
    from liplab.parallel import Executor, Task, remove_stale_temporaries

    rec = load_recipe(recipe_path, profile)
    recipe_path = str(Path(recipe_path).absolute())
    out = Path(out).absolute()
    _check_out(out, overwrite)
    if subjects:
        unknown = sorted(set(subjects) - set(rec.subjects))
        if unknown:
            raise InputError(f"recipe has no subject(s) {', '.join(unknown)}; it has {', '.join(rec.subjects)}")
    _check_space(rec, out)
    timer = Timer()
    t_all = time.perf_counter()
    _remove_stale_builds(out)
    tmp = out.parent / f".{out.name}.building-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    build_lock = path_lock(tmp)  # held until the end: a later run sees this build is alive
    build_lock.__enter__()
    try:
        with timer.stage("setup"):
            world = _world(recipe_path, profile)
            hq = world.hq
            ds = Dataset.create(tmp, recipe_text=rec.text, provenance={})
            (tmp / "tracker").mkdir()
            save_model(tmp / "tracker" / "model.npz", world.tracker.to_arrays(),
                       {"kind": "tracker_model", "blendshape_names": world.tracker.blendshape_names,
                        "contour_level": world.tracker.contour_level, "units": "mm (model space)",
                        "identity_params": list(fm.SHAPE_PARAMS), "n_blendshapes": len(world.tracker.blendshape_names)})
            (tmp / "truth").mkdir()
            tri, bary, _ = true_correspondence(hq, world.tracker.u, world.tracker.t)
            with open(tmp / "truth" / "correspondence.npz", "wb") as fh:
                np.savez(fh, tracker_tri_on_hq=tri, tracker_bary_on_hq=bary, hq_u=hq.u, hq_t=hq.t,
                         tracker_u=world.tracker.u, tracker_t=world.tracker.t)
            chosen = [s for s in rec.subjects if not subjects or s in subjects]
            for s in chosen:
                ds.add_subject(s)
        plan = [t for t in rec.takes if t.subject in chosen]
        # longest takes first, so the last tasks on a cluster are short ones
        plan = sorted(plan, key=lambda t: -t.n_frames)
        tasks = [Task(generate_take_task, (recipe_path, profile, str(tmp), t.subject, t.name),
                      f"{t.subject}/{t.name} 0-{t.n_frames - 1}") for t in plan]
        with timer.stage("takes (wall)"):
            with (executor or Executor()) as ex:
                results = ex.run(tasks, desc="synth")
                n_workers = ex.n_workers
        for r in results:
            for k, v in r["seconds"].items():
                timer.seconds[k] = timer.seconds.get(k, 0.0) + v
        n_frames = sum(r["frames"] for r in results)
        remove_stale_temporaries(tmp)
        # roles, not names: the manifest says what each take is for (liplab.dataset.manifest)
        from liplab.dataset.manifest import Manifest, SubjectEntry, TakeEntry

        ds.set_manifest(Manifest({s: SubjectEntry(bool(rec.subjects[s].train)) for s in chosen},
                                 {(t.subject, t.name): TakeEntry(t.kind, t.lighting) for t in rec.takes
                                  if t.subject in chosen}))
        total = time.perf_counter() - t_all
        prov = {"generator": "liplab.synth", "liplab_version": __version__, "recipe": Path(recipe_path).name,
                "profile": profile, "seed": rec.seed, "frames": n_frames,
                "subjects": {s: {"train": rec.subjects[s].train, "outdoor": rec.subjects[s].outdoor,
                                 "lighting": rec.subjects[s].lighting} for s in chosen}}
        ds.set_provenance(prov)
        # wall times vary from run to run: kept out of dataset.usda so that the dataset is bitwise reproducible
        timing = {"seconds": {k: round(v, 2) for k, v in timer.seconds.items()}, "seconds_total": round(total, 2),
                  "workers": n_workers}
        atomic_write_text(tmp / "generation_log.json", json.dumps({**prov, **timing}, indent=2))
        prov = {**prov, **timing}
        # swap the finished dataset into place
        if out.exists():
            old = out.parent / f".{out.name}.old-{os.getpid()}"
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        build_lock.__exit__(None, None, None)
    log(f"wrote dataset {out} ({n_frames} frames, {len(chosen)} subjects) in {total:.1f} s")
    return prov
