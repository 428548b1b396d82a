"""Dataset-level contour detection behind ``liplab contours train|detect|evaluate``.

**Conditions.** Takes are grouped by their illumination condition, the take attribute
``liplab:lighting`` (e.g. ``studio``, ``studio_warm``, ``outdoor_sun``; takes without it form the
condition ``default``). The paper retrains the detectors per illumination, so one inner and one
outer detector are trained per condition.

**Labelled frames.** Labels are the true contour polylines of ``<subject>/labels/<take>.json``
(``{"camera", "image_size": [W, H], "frames": {"<i>": {"outer": [[[x, y], ...], ...], "inner": [...]}}}``).
A condition's detectors are trained from ``labels_per_condition`` frames (default 8) spread evenly
over the labelled frames of its *training takes*: takes with ``liplab:kind = "train"``; for a
condition without such takes (the outdoor light of the synthetic world), the *calibration* takes
(``liplab:kind = "calibration"``: labelled, never evaluated) of the training subjects; imported
takes without a kind count as training takes. Test and outdoor takes never give a training frame. The chosen frames are recorded in the model index; the evaluation leaves out
every take that gave a training frame. Frames are the inpainted ones (``frameInpainted``) when a take has them, else the raw
frames; the mouth ROI comes from the frame's 68 landmarks (frames without landmarks are skipped).

**Outputs.** ``train`` writes ``DIR/<condition>/{inner,outer}.npz`` and the index
``DIR/detectors.json``; ``detect`` writes per frame an EXR with channels ``inner`` and ``outer``
(float32 in [0, 1]; header: camera, frame, detector, condition, roi, source, status) to
``<subject>/contours/<camera>/<take>/<frame>.exr`` and registers them as the take's ``contours``
assets. A frame without landmarks gets all-zero maps and ``status = "no-landmarks"``.
"""

from __future__ import annotations

import functools

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from liplab.errors import InputError
from liplab.log import log, progress, warn

INDEX = "detectors.json"
INDEX_FORMAT = "liplab-contour-detectors"
INDEX_VERSION = 1
KIND = "contours"


# ------------------------------------------------------------------------------- take helpers
def take_attr(take, name: str, default=None):
    try:
        return take.read_attribute("", name)
    except InputError:
        return default


def take_condition(take, manifest=None) -> str:
    """The take's illumination condition: its condition in the dataset manifest (``manifest``, else its
    dataset's; ``--condition`` of the converters), else ``liplab:lighting``, else ``default``."""
    sub = getattr(take, "subject", None)
    if manifest is None and sub is not None and getattr(sub, "dataset", None) is not None:
        manifest = sub.dataset.manifest()
    if manifest is not None and sub is not None:
        entry = manifest.takes.get((sub.name, take.name))
        if entry is not None and entry.condition:
            return str(entry.condition)
    return str(take_attr(take, "lighting", "default"))


def frame_source(take, camera: str) -> str:
    """``frameInpainted`` when the take has inpainted frames for ``camera``, else ``frame``."""
    kinds = take.asset_kinds(camera)
    if "frameInpainted" in kinds:
        return "frameInpainted"
    if "frame" in kinds:
        if bool(take_attr(take, "tattooed", False)):
            warn(f"take {take.name}: tattooed but not inpainted: the contours are detected on the tattooed "
                 f"frames (run `liplab inpaint` first)")
        return "frame"
    raise InputError(f"take {take.name}: camera {camera} has no frames")


def read_labels(subject, take_name: str, camera: str) -> tuple[dict[int, dict], tuple[int, int] | None]:
    """Contour labels of a take: ({frame: {"outer": [(n, 2)], "inner": [(n, 2)]}}, image size) or ({}, None)."""
    path = subject.dir / "labels" / f"{take_name}.json"
    if not path.is_file():
        return {}, None
    try:
        doc = json.loads(path.read_text())
        if doc.get("camera", camera) != camera:
            return {}, None
        size = tuple(int(v) for v in doc["image_size"]) if "image_size" in doc else None
        out = {}
        for key, val in doc["frames"].items():
            out[int(key)] = {k: [np.asarray(p, np.float64).reshape(-1, 2) for p in val.get(k, [])]
                             for k in ("outer", "inner")}
    except (ValueError, KeyError, TypeError, AttributeError) as err:
        raise InputError(f"{path}: not a contour label file ({type(err).__name__}: {err})") from None
    return out, size


@dataclass
class LabelledFrame:
    subject: str
    take: str
    frame: int
    image: Path
    landmarks: np.ndarray
    contours: dict
    label_size: tuple | None = None

    @property
    def tag(self) -> str:
        return f"{self.subject}/{self.take}/{self.frame}"

    def load(self) -> np.ndarray:
        """The frame (H, W, 3) uint8 RGB; InputError when the labels were made for another image size."""
        from liplab.dataset.images import read_image

        img = read_image(self.image)
        if self.label_size is not None and tuple(self.label_size) != (img.shape[1], img.shape[0]):
            raise InputError(f"labels of {self.subject}/{self.take} are for {self.label_size[0]}x{self.label_size[1]} "
                             f"images but frame {self.frame} ({self.image}) is {img.shape[1]}x{img.shape[0]}")
        return img


def labelled_frames(subject, take, camera: str) -> list[LabelledFrame]:
    """Frames of a take that have labels and landmarks."""
    labels, size = read_labels(subject, take.name, camera)
    if not labels:
        return []
    paths = take.assets(camera, frame_source(take, camera))
    lm = _landmarks(take, camera, len(paths))
    out = []
    for i, p in enumerate(paths):
        if i in labels and np.all(np.isfinite(lm[i][48:68])):
            out.append(LabelledFrame(subject.name, take.name, i, p, lm[i], labels[i], size))
    return out


def _landmarks(take, camera: str, n: int) -> np.ndarray:
    try:
        lm = np.asarray(take.read_frame_data(f"Capture/Cameras/{camera}", "landmarks"), np.float64)
    except InputError:
        raise InputError(f"take {take.name}: camera {camera} has no 68-point landmarks (needed for the mouth "
                         f"region; run a landmark detector first)") from None
    if lm.shape != (n, 68, 2):
        raise InputError(f"take {take.name}: landmarks have shape {lm.shape}, expected ({n}, 68, 2)")
    return lm


# ------------------------------------------------------------------------------------ training
def _is_fallback_take(kind, subject_trains: bool) -> bool:
    """A calibration take of a training subject (labelled, never evaluated: the detectors of a
    condition without train takes, e.g. outdoor light, learn from it). Test and outdoor takes are
    never used for training: they are what the detectors are evaluated on."""
    return kind == "calibration" and subject_trains


def plan_training(ds, *, labels_per_condition: int = 8, camera: str = "mono",
                  subjects: list[str] | None = None) -> dict[str, list[LabelledFrame]]:
    """Labelled training frames per condition (see the module docstring for the rule)."""
    if labels_per_condition < 1:
        raise InputError(f"--labels-per-condition must be >= 1, got {labels_per_condition}")
    names = ds.subjects() if subjects is None else subjects
    for s in names:
        if s not in ds.subjects():
            raise InputError(f"no subject {s!r} in {ds.root} (has: {', '.join(ds.subjects())})")
    by_cond: dict[str, dict[str, list]] = {}
    for s in names:
        sub = ds.subject(s)
        takes = [(t, sub.take(t)) for t in sub.takes()]
        man = ds.manifest()            # roles, not names (derived from the take's kind when not stored)
        kinds = {t: (man.role(s, t) if (s, t) in man.takes else None) for t, _ in takes}
        trains = any(k == "train" for k in kinds.values())
        for t, tk in takes:
            if camera not in tk.cameras():
                continue
            cond = take_condition(tk, man)
            slot = by_cond.setdefault(cond, {"train": [], "fallback": []})
            kind = kinds[t]
            if kind == "train" or kind is None:
                slot["train"].append((sub, tk))
            elif _is_fallback_take(kind, trains):
                slot["fallback"].append((sub, tk))
    plan = {}
    for cond, slot in sorted(by_cond.items()):
        pool = []
        for sub, tk in (slot["train"] or slot["fallback"]):
            try:
                pool.extend(labelled_frames(sub, tk, camera))
            except InputError as err:
                warn(f"condition {cond}: skipping take {sub.name}/{tk.name}: {err}")
        if not pool:
            continue
        n = min(labels_per_condition, len(pool))
        idx = np.unique(np.round(np.linspace(0, len(pool) - 1, n)).astype(int))
        plan[cond] = [pool[i] for i in idx]
    if not plan:
        raise InputError(f"{ds.root}: no labelled training frames (labels/<take>.json with landmarks) for camera "
                         f"{camera}")
    return plan


@dataclass
class TrainSummary:
    conditions: dict = field(default_factory=dict)   # cond -> dict(frames, image_size, seconds, files)
    out: Path | None = None


def train_dataset(root, out, *, labels_per_condition: int = 8, backend: str = "hgb", camera: str = "mono",
                  subjects: list[str] | None = None, overwrite: bool = False, max_iter: int | None = None,
                  seed: int = 0) -> TrainSummary:
    """Train an inner and an outer detector per illumination condition; write them and the index to ``out``."""
    from liplab.contours.detector import ContourDetector, mouth_roi
    from liplab.dataset import Dataset
    from liplab.io_utils import atomic_write_text

    ds = Dataset.open(root)
    out = Path(out)
    index_path = out / INDEX
    if index_path.exists() and not overwrite:
        raise InputError(f"{index_path} already exists (use --overwrite to replace the detectors)")
    plan = plan_training(ds, labels_per_condition=labels_per_condition, camera=camera, subjects=subjects)
    out.mkdir(parents=True, exist_ok=True)
    summary = TrainSummary(out=out)
    index = {"format": INDEX_FORMAT, "format_version": INDEX_VERSION, "camera": camera, "backend": backend,
             "labels_per_condition": labels_per_condition, "dataset": str(ds.root), "conditions": {}}
    kw = {} if max_iter is None else {"max_iter": max_iter}
    for cond, frames in plan.items():
        t0 = time.perf_counter()
        images = [f.load() for f in frames]
        sizes = {(im.shape[1], im.shape[0]) for im in images}
        if len(sizes) > 1:
            raise InputError(f"condition {cond}: labelled frames have several image sizes {sorted(sizes)}; "
                             f"a detector is trained for one camera size")
        size = sizes.pop()
        rois = [mouth_roi(f.landmarks, size) for f in frames]
        cdir = out / _safe_name(cond)
        cdir.mkdir(exist_ok=True)
        entry = {"image_size": list(size), "frames": [f.tag for f in frames]}
        for kind in ("inner", "outer"):
            det = ContourDetector(kind, backend=backend, seed=seed, **kw)
            det.fit(images, [f.contours[kind] for f in frames], rois)
            path = det.save(cdir / f"{kind}.npz", overwrite=overwrite)
            entry[kind] = path.relative_to(out).as_posix()
            entry[f"{kind}_positives"] = det.n_positives_
        secs = time.perf_counter() - t0
        entry["seconds"] = round(secs, 2)
        index["conditions"][cond] = entry
        summary.conditions[cond] = entry
        log(f"condition {cond}: trained inner+outer ({backend}) on {len(frames)} labelled frames "
            f"({size[0]}x{size[1]}) in {secs:.1f} s -> {cdir}")
    atomic_write_text(index_path, json.dumps(index, indent=2), overwrite=True)
    log(f"wrote {index_path}")
    return summary


def _safe_name(cond: str) -> str:
    import re

    return re.sub(r"[^A-Za-z0-9_.-]+", "_", cond) or "default"


def load_index(models) -> dict:
    models = Path(models)
    path = models / INDEX if models.is_dir() else models
    if not path.is_file():
        raise InputError(f"no contour detectors at {models} (expected {INDEX}; run `liplab contours train`)")
    try:
        index = json.loads(path.read_text())
    except ValueError as err:
        raise InputError(f"{path} is not a contour detector index ({err})") from None
    if index.get("format") != INDEX_FORMAT:
        raise InputError(f"{path} is not a contour detector index (format {index.get('format')!r})")
    if index.get("format_version") != INDEX_VERSION:
        raise InputError(f"{path} has index version {index.get('format_version')!r}, this liplab reads "
                         f"{INDEX_VERSION} (retrain with `liplab contours train`)")
    index["_dir"] = str(path.parent)
    return index


def load_detectors(index: dict, condition: str) -> dict:
    from liplab.contours.detector import ContourDetector

    conds = index["conditions"]
    if condition not in conds:
        raise InputError(f"no contour detectors for condition {condition!r} in {index['_dir']} (trained: "
                         f"{', '.join(sorted(conds)) or 'none'}); train them or pass --condition")
    base = Path(index["_dir"])
    return {k: ContourDetector.load(base / conds[condition][k], kind=k) for k in ("inner", "outer")}


# ------------------------------------------------------------------------------------ detection
@dataclass
class DetectSummary:
    takes: list = field(default_factory=list)   # (subject, take, condition, frames, failed, seconds)

    @property
    def frames(self) -> int:
        return sum(t[3] for t in self.takes)

    @property
    def seconds(self) -> float:
        return sum(t[5] for t in self.takes)


def detect_take(root: str, models: str, subject: str, take_name: str, camera: str, condition: str | None,
                overwrite: bool) -> tuple:
    """Detect both contours on every frame of one take; write the EXR maps and register them. (Task body.)"""
    from liplab.contours.detector import detect, mouth_roi
    from liplab.dataset import Dataset
    from liplab.dataset.exr import write_exr
    from liplab.dataset.images import read_image

    t0 = time.perf_counter()
    ds = Dataset.open(root)
    take = ds.subject(subject).take(take_name)
    if KIND in take.asset_kinds(camera) and not overwrite:
        raise InputError(f"take {subject}/{take_name} already has contour maps for camera {camera} "
                         f"(use --overwrite to replace them)")
    index = load_index(models)
    cond = condition or take_condition(take)
    dets = load_detectors(index, cond)
    source = frame_source(take, camera)
    paths = take.assets(camera, source)
    lm = _landmarks(take, camera, len(paths))
    from liplab.dataset import assets

    name = f"liplab.contours boosted {dets['outer'].backend} ({cond})"
    written, failed = [], 0
    # the maps go to a staging folder and are switched to with the take as one unit: a kill or an error
    # leaves the take with its previous maps, complete
    with assets.staging(take, camera, KIND) as outdir:
        for i in progress(range(len(paths)), desc=f"contours {subject}/{take_name}", total=len(paths)):
            img = read_image(paths[i])
            header = {"camera": camera, "frame": i, "detector": name, "condition": cond, "source": source}
            try:
                roi = mouth_roi(lm[i], (img.shape[1], img.shape[0]))
            except InputError:
                roi = None
            if roi is None:
                H, W = img.shape[:2]
                maps = {"inner": np.zeros((H, W), np.float32), "outer": np.zeros((H, W), np.float32)}
                header["status"] = "no-landmarks"
                failed += 1
            else:
                maps = detect(img, roi, dets)
                header["status"] = "ok"
                header["roi"] = ",".join(str(v) for v in roi)
            path = outdir / f"{i:06d}.exr"
            write_exr(path, {"inner": maps["inner"], "outer": maps["outer"]}, header, overwrite=True)
            written.append(path.name)
        assets.install(take, camera, KIND, outdir, written)
    return subject, take_name, cond, len(written), failed, time.perf_counter() - t0


def detect_dataset(root, models, *, subjects: str | None = None, takes: str | None = None, camera: str = "mono",
                   overwrite: bool = False, condition: str | None = None, workers: int | None = None,
                   scheduler: str | None = None, executor=None) -> DetectSummary:
    """Run the detectors of each take's condition (or ``condition``) on the selected takes.

    ``executor``: an open or closed :class:`liplab.parallel.Executor` to use instead of one made from
    ``workers``/``scheduler`` (e.g. one cluster shared by several stages)."""
    from liplab.dataset.select import select_takes
    from liplab.parallel import Executor, Task

    ds, chosen = select_takes(root, subjects=subjects, takes=takes)
    index = load_index(models)
    if index.get("camera", camera) != camera:
        raise InputError(f"the detectors in {models} were trained for camera {index.get('camera')!r}, not {camera!r}")
    todo = []
    man = ds.manifest()
    for sub, t in chosen:
        take = sub.take(t)
        if camera not in take.cameras():
            continue
        cond = condition or take_condition(take, man)
        if cond not in index["conditions"]:
            raise InputError(f"take {sub.name}/{t} has condition {cond!r} but {models} has detectors for "
                             f"{', '.join(sorted(index['conditions']))}; train them or pass --condition")
        if KIND in take.asset_kinds(camera) and not overwrite:
            raise InputError(f"take {sub.name}/{t} already has contour maps for camera {camera} "
                             f"(use --overwrite to replace them)")
        todo.append(Task(detect_take, (str(ds.root), str(Path(models).resolve()), sub.name, t, camera, condition,
                                       overwrite), f"{sub.name}/{t}"))
    summary = DetectSummary()
    with (executor or Executor(workers, scheduler)) as ex:
        for res in ex.run(todo, desc="contours detect"):
            summary.takes.append(res)
            s, t, cond, n, failed, secs = res
            extra = f", {failed} frame(s) without landmarks (zero maps, status no-landmarks)" if failed else ""
            log(f"wrote {n} contour maps of {s}/{t} ({cond}) in {secs:.1f} s{extra}")
    return summary


# ------------------------------------------------------------------------------------ evaluation
def evaluate_dataset(root, models, *, camera: str = "mono", tol_px: float = 2.0, kinds=("test", "outdoor"),
                     cross_condition: str | None = "studio", max_frames: int | None = None,
                     conditions: list[str] | None = None, executor=None) -> list[dict]:
    """Boundary F-measures on unseen labelled frames, per condition: the condition's own detectors,
    Canny, and (``cross_condition``) the detectors of another condition applied without retraining.

    Takes that gave training frames are excluded entirely. When the cross detectors were trained on another image
    size, the frame is resampled to that size and the maps back (the detectors are scale-specific).
    Returns rows dict(condition, detectors, kind_filter, frames, outer_f, inner_f, ...).
    ``conditions``: only these illumination conditions. ``executor`` (:class:`liplab.parallel.Executor`
    on a cluster): one task per condition, the same rows in the same order.
    """
    if executor is not None and executor.distributed:
        from liplab.parallel import Task

        conds = conditions or _evaluation_conditions(root, camera, kinds)
        tasks = [Task(functools.partial(evaluate_dataset, camera=camera, tol_px=tol_px, kinds=kinds,
                                        cross_condition=cross_condition, max_frames=max_frames, conditions=[c]),
                      (str(root), str(models)), f"contours {c}") for c in conds]
        with executor:
            rows = [r for part in executor.run(tasks, desc="contour quality") for r in part]
        if not rows:
            raise InputError(f"{root}: no unseen labelled frames of kind {', '.join(kinds)} to evaluate")
        return rows
    import cv2

    from liplab.contours.detector import detect, mouth_roi
    from liplab.contours.evaluate import boundary_prf_dataset, canny_baseline
    from liplab.dataset import Dataset

    ds = Dataset.open(root)
    index = load_index(models)
    # Leave out whole takes that gave training frames: their other frames are near-duplicates.
    used = {tag.rsplit("/", 1)[0] for entry in index["conditions"].values() for tag in entry["frames"]}
    pools: dict[str, list[LabelledFrame]] = {}
    man = ds.manifest()
    for s in ds.subjects():
        sub = ds.subject(s)
        for t in sub.takes():
            tk = sub.take(t)
            if (s, t) not in man.takes or man.role(s, t) not in kinds or camera not in tk.cameras():
                continue
            if f"{s}/{t}" in used or (conditions is not None and take_condition(tk, man) not in conditions):
                continue
            frames = labelled_frames(sub, tk, camera)
            pools.setdefault(take_condition(tk, man), []).extend(frames)
    rows = []
    for cond, frames in sorted(pools.items()):
        if max_frames is not None and len(frames) > max_frames:
            idx = np.round(np.linspace(0, len(frames) - 1, max_frames)).astype(int)
            frames = [frames[i] for i in idx]
        if not frames:
            continue
        images = [f.load() for f in frames]
        rois = [mouth_roi(f.landmarks, (im.shape[1], im.shape[0])) for f, im in zip(frames, images)]
        gts = {k: [f.contours[k] for f in frames] for k in ("outer", "inner")}
        variants = []
        if cond in index["conditions"]:
            variants.append((cond, "retrained for this condition"))
        if cross_condition and cross_condition in index["conditions"] and cross_condition != cond:
            variants.append((cross_condition, f"{cross_condition} detectors, not retrained"))
        for det_cond, what in variants:
            dets = load_detectors(index, det_cond)
            W, H = dets["outer"].image_size_
            maps = []
            for f, im in zip(frames, images):
                h0, w0 = im.shape[:2]
                if (w0, h0) == (W, H):
                    maps.append(detect(im, mouth_roi(f.landmarks, (W, H)), dets))
                    continue
                sx, sy = W / w0, H / h0
                small = cv2.resize(im, (W, H), interpolation=cv2.INTER_AREA if sx < 1 else cv2.INTER_LINEAR)
                lm = f.landmarks * [sx, sy]
                m = detect(small, mouth_roi(lm, (W, H)), dets)
                maps.append({k: cv2.resize(v, (w0, h0), interpolation=cv2.INTER_LINEAR) for k, v in m.items()})
            row = {"condition": cond, "detectors": what, "frames": len(frames)}
            for k in ("outer", "inner"):
                r = boundary_prf_dataset([m[k] for m in maps], gts[k], rois, tol_px=tol_px)
                row[f"{k}_f"], row[f"{k}_p"], row[f"{k}_r"] = r["f"], r["precision"], r["recall"]
            rows.append(row)
        canny = [canny_baseline(im, roi) for im, roi in zip(images, rois)]
        row = {"condition": cond, "detectors": "Canny (OpenCV, mouth ROI)", "frames": len(frames)}
        for k in ("outer", "inner"):
            r = boundary_prf_dataset(canny, gts[k], rois, tol_px=tol_px, thin=False)
            row[f"{k}_f"], row[f"{k}_p"], row[f"{k}_r"] = r["f"], r["precision"], r["recall"]
        rows.append(row)
    if not rows:
        raise InputError(f"{root}: no unseen labelled frames of kind {', '.join(kinds)} to evaluate")
    return rows


def _evaluation_conditions(root, camera: str, kinds) -> list[str]:
    """Sorted illumination conditions of the takes :func:`evaluate_dataset` would look at."""
    from liplab.dataset import Dataset

    ds = Dataset.open(root)
    out = set()
    man = ds.manifest()
    for s in ds.subjects():
        sub = ds.subject(s)
        for t in sub.takes():
            tk = sub.take(t)
            if (s, t) in man.takes and man.role(s, t) in kinds and camera in tk.cameras():
                out.add(take_condition(tk, man))
    return sorted(out)


def rows_markdown(rows: list[dict], *, tol_px: float, command: str) -> str:
    lines = [f"Boundary F-measure at {tol_px:g} px (BSDS-style matching, one threshold per set: ODS), on unseen "
             f"frames. Regenerate: `{command}`.", "",
             "| condition | detectors | frames | outer F (P / R) | inner F (P / R) |", "|---|---|---:|---|---|"]
    for r in rows:
        lines.append(f"| {r['condition']} | {r['detectors']} | {r['frames']} | "
                     f"{r['outer_f']:.3f} ({r['outer_p']:.2f} / {r['outer_r']:.2f}) | "
                     f"{r['inner_f']:.3f} ({r['inner_p']:.2f} / {r['inner_r']:.2f}) |")
    return "\n".join(lines) + "\n"
