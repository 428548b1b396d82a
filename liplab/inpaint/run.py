"""Dataset driver of the inpainting stage (`liplab inpaint DATASET`).

Per subject: the reference capture (the un-tattooed neutral HQ mesh in ``subject.usda`` with UVs and
the lip vertex mask, plus the take holding its image: ``liplab:kind = "reference"`` or named
``reference``) gives the lip texture once; then every tattooed take (``liplab:tattooed = true``) is
inpainted frame by frame from its GroundTruth mesh and camera, and written as ``frameInpainted``
assets: ``<subject>/frames_inpainted/<cam>/<take>/<frame:06d>.png``.

Writes are atomic per take: the PNGs go to a hidden folder beside the final one, which replaces it
only once every frame is done; then the take layer is saved (itself atomic). An interrupted or
failed take leaves the previous state of that take untouched.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from liplab.dataset.select import select_names
from liplab.errors import InputError
from liplab.inpaint.frame import (InkMap, InpaintParams, LipMesh, build_reference_texture, detect_ink, fill_frame,
                                  prepare_frame)
from liplab.inpaint.texture import LipTexture
from liplab.log import log, progress, warn

KIND = "frameInpainted"
MAP_FRAMES = 16       # frames per take whose detections build the texture-space ink map


@dataclass
class Reference:
    """What a subject's takes share: the reference mesh topology, lip mask and texture."""

    mesh: LipMesh
    lip_vertices: np.ndarray
    texture: LipTexture
    take: str


@dataclass
class Summary:
    """Result of :func:`inpaint_dataset`: per take (subject, take, frames, seconds)."""

    takes: list[tuple[str, str, int, float]] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)   # (subject, take) not tattooed

    @property
    def frames(self) -> int:
        return sum(t[2] for t in self.takes)

    @property
    def seconds(self) -> float:
        return sum(t[3] for t in self.takes)


def is_tattooed(take) -> bool:
    """``liplab:tattooed`` of a take (False when absent)."""
    try:
        return bool(take.read_attribute("", "tattooed"))
    except InputError:
        return False


def _take_kind(take) -> str | None:
    try:
        return str(take.read_attribute("", "kind"))
    except InputError:
        return None


def find_reference_take(subject):
    """The take holding the reference capture's image: ``liplab:kind = "reference"``, else the take
    named ``reference``; InputError when there is none."""
    names = subject.takes()
    for name in names:
        t = subject.take(name)
        if _take_kind(t) == "reference":
            return t
    if "reference" in names:
        return subject.take("reference")
    raise InputError(f"subject {subject.name} has no reference capture take (a take named 'reference' or "
                     f"with liplab:kind = \"reference\"): the inpainting needs its un-tattooed image")


def load_reference(subject, camera: str = "mono", params: InpaintParams | None = None) -> Reference:
    """Reference mesh, lip mask and lip texture of ``subject`` (InputError when something is missing)."""
    from liplab.dataset.images import read_image

    check_reference(subject)
    ref = subject.read_reference()
    if ref.get("uv") is None:
        raise InputError(f"subject {subject.name}: the reference mesh has no texture coordinates (primvars:st)")
    lip = ref.get("lip_vertices")
    if lip is None:
        raise InputError(f"subject {subject.name}: the reference mesh has no lip_vertices mask "
                         f"(liplab:lip_vertices, (V,) bool)")
    lip = np.asarray(lip, bool)
    if lip.shape != (len(ref["points"]),):
        raise InputError(f"subject {subject.name}: lip_vertices has shape {lip.shape}, expected "
                         f"({len(ref['points'])},)")
    take = find_reference_take(subject)
    if is_tattooed(take):
        raise InputError(f"subject {subject.name}: reference take {take.name} is marked tattooed")
    cam = take.read_camera(camera)
    paths = take.assets(camera, "frame")
    img = read_image(paths[0])
    if img.shape[:2] != (cam.height, cam.width):
        raise InputError(f"{paths[0]}: image is {img.shape[1]}x{img.shape[0]} but camera {cam.name} of take "
                         f"{take.name} is {cam.width}x{cam.height}")
    tex = build_reference_texture(img, ref["points"], ref["faces"], ref["uv"], lip, cam, params)
    return Reference(mesh=LipMesh.build(ref["faces"], ref["uv"], lip), lip_vertices=lip, texture=tex,
                     take=take.name)



def plan(ds, subjects: list[str] | None = None, takes: list[str] | None = None):
    """([(subject name, [take names])] to inpaint, [(subject, take)] skipped): the tattooed takes.

    Explicitly requested takes that are not tattooed are an InputError; others are skipped.
    """
    out, skipped = [], []
    for sname in select_names(ds.subjects(), subjects, "subject(s)", f"dataset {ds.root}"):
        subj = ds.subject(sname)
        names = subj.takes()
        chosen = []
        for tname in names if not takes else [t for t in names if t in takes]:
            t = subj.take(tname)
            if is_tattooed(t):
                chosen.append(tname)
            elif takes:
                raise InputError(f"take {sname}/{tname} is not tattooed (liplab:tattooed is false or missing): "
                                 f"nothing to inpaint")
            else:
                skipped.append((sname, tname))
        if chosen:
            out.append((sname, chosen))
    if takes:
        found = {t for _, ts in out for t in ts}
        missing = [t for t in takes if t not in found]
        if missing:
            raise InputError(f"no selected subject has take(s) {', '.join(missing)}")
    return out, skipped


def check_reference(subject) -> None:
    """Cheap check that ``subject`` has what :func:`load_reference` needs (InputError otherwise)."""
    if not subject.has_reference():
        raise InputError(f"subject {subject.name} has no reference capture (subject.usda /Subject/Reference)")
    find_reference_take(subject)


def inpaint_frames(take, ref: Reference, *, camera: str = "mono", params: InpaintParams | None = None,
                   map_frames: int = MAP_FRAMES, show_progress: bool = True, pool=None):
    """Yield ``(frame index, FrameResult)`` for every frame of a tattooed take, in order.

    Two passes: the ink detections of up to ``map_frames`` evenly spread frames build the take's
    texture-space :class:`~liplab.inpaint.frame.InkMap` (the tattoo stays on the same texels while
    the detector's mistakes move with pose and light), then every frame is detected again with that
    map as a prior and filled. InputError when the take's mesh topology differs from the reference
    capture or a frame's image size differs from the camera.
    """
    from liplab.dataset.images import read_image

    params = params or InpaintParams()
    cam = take.read_camera(camera)
    frames = take.assets(camera, "frame")
    faces = take.read_faces("GroundTruth").astype(np.int64)
    if faces.shape != ref.mesh.faces.shape or not np.array_equal(faces, ref.mesh.faces):
        raise InputError(f"take {take.name}: GroundTruth topology ({faces.shape[0]} triangles) differs from the "
                         f"reference capture's ({ref.mesh.faces.shape[0]}); the lip texture cannot be mapped")
    uv = take.read_uv("GroundTruth")
    mesh = ref.mesh if uv is None else LipMesh.build(faces, uv, ref.lip_vertices)
    H = take.read_mesh("GroundTruth")
    n = len(frames)
    if len(H) != n:
        raise InputError(f"take {take.name}: {len(H)} GroundTruth frames but {n} {camera} frames")
    label = f"{take.subject.name}/{take.name}" if take.subject else take.name
    own_pool = pool is None
    # PNG decoding runs in a thread beside the computation (OpenCV releases the GIL).
    pool = ThreadPoolExecutor(max_workers=2) if own_pool else pool

    def prepare(f, img):
        if img.shape[:2] != (cam.height, cam.width):
            raise InputError(f"take {take.name} frame {f} ({frames[f].name}): image is {img.shape[1]}x"
                             f"{img.shape[0]} but camera {cam.name} is {cam.width}x{cam.height}")
        try:
            return prepare_frame(img, H[f], mesh, cam, ref.texture, params)
        except InputError as err:
            raise InputError(f"take {take.name} frame {f}: {err}") from None

    def prefetched(order):
        """(frame, image) in ``order`` with two reads in flight."""
        futs = {f: pool.submit(read_image, frames[f]) for f in order[:2]}
        for i, f in enumerate(order):
            if i + 2 < len(order):
                futs[order[i + 2]] = pool.submit(read_image, frames[order[i + 2]])
            yield f, futs.pop(f).result()

    try:
        # pass 1: the take's ink map (the prepared frames are kept for pass 2)
        sample = sorted(set(np.linspace(0, n - 1, min(n, max(1, map_frames))).round().astype(int).tolist()))
        ink_map = InkMap(ref.texture)
        cache = {}
        it = prefetched(sample)
        for f, img in (progress(it, desc=f"ink map {label}", total=len(sample)) if show_progress else it):
            fd = prepare(f, img)
            ink_map.add(fd, detect_ink(fd, params))
            cache[f] = fd
        prior = ink_map.map()
        # pass 2: detect with the map, fill
        unseen = []
        rest = prefetched([f for f in range(n) if f not in cache])
        nxt = next(rest, None)
        it = progress(range(n), desc=f"inpaint {label}", total=n) if show_progress else range(n)
        for f in it:
            if f in cache:
                fd = cache.pop(f)
            else:
                fd = prepare(f, nxt[1])
                nxt = next(rest, None)
            if fd.count == 0:
                unseen.append(f)
            yield f, fill_frame(fd, detect_ink(fd, params, ref.texture, prior), params)
        if unseen:
            warn(f"take {take.name}: the lips are not visible in {len(unseen)} frames (e.g. frame {unseen[0]}); "
                 f"those frames are copied unchanged")
    finally:
        if own_pool:
            pool.shutdown(wait=True, cancel_futures=True)


def inpaint_take(take, ref: Reference, *, camera: str = "mono", overwrite: bool = False,
                 params: InpaintParams | None = None, map_frames: int = MAP_FRAMES,
                 show_progress: bool = True) -> tuple[int, float]:
    """Inpaint every frame of one tattooed take (:func:`inpaint_frames`) and register the
    ``frameInpainted`` assets ``<subject>/frames_inpainted/<cam>/<take>/<frame:06d>.png``.

    Returns (frames written, seconds). InputError, with nothing changed, when the take already has
    inpainted assets (or files in their folder) and not ``overwrite``, or on bad input.
    """
    from liplab.dataset.images import write_image

    params = params or InpaintParams()
    t0 = time.perf_counter()
    out_dir = take.default_asset_dir(camera, KIND)
    if not overwrite:
        if KIND in take.asset_kinds(camera):
            raise InputError(f"take {take.name} already has {KIND} assets for camera {camera} "
                             f"(use --overwrite to replace them)")
        if out_dir.exists() and any(out_dir.iterdir()):
            raise InputError(f"{out_dir} already holds inpainted frames (use --overwrite to replace them)")
    from liplab.dataset import assets

    params_attr = {**params.to_dict(), "map_frames": map_frames}
    pool = ThreadPoolExecutor(max_workers=2)    # PNG encoding beside the computation
    pending = []
    count = 0
    try:
        # the frames go to a staging folder and are switched to with the take as one unit: a kill or an
        # error leaves the take with its previous inpainted frames, complete
        with assets.staging(take, camera, KIND) as folder:
            try:
                for f, res in inpaint_frames(take, ref, camera=camera, params=params, map_frames=map_frames,
                                             show_progress=show_progress, pool=pool):
                    pending.append(pool.submit(write_image, folder / take.default_asset_path(camera, KIND, f).name,
                                               res.image))
                    if len(pending) > 4:
                        pending.pop(0).result()
                    count += 1
                while pending:
                    pending.pop(0).result()
            except BaseException:
                pool.shutdown(wait=True, cancel_futures=True)  # running writes end before their folder goes
                raise
            names = [take.default_asset_path(camera, KIND, f).name for f in range(count)]
            assets.install(take, camera, KIND, folder, names, before_save=lambda t: t.write_attribute(
                f"Capture/Cameras/{camera}", "inpaintParams", params_attr))
    finally:
        pool.shutdown(wait=True)
    return count, time.perf_counter() - t0


def inpaint_dataset(root: str | os.PathLike, *, subjects: list[str] | None = None, takes: list[str] | None = None,
                    overwrite: bool = False, camera: str = "mono", params: InpaintParams | None = None,
                    executor=None) -> Summary:
    """Inpaint every tattooed take of a dataset (or the selected subjects/takes); see the module doc.

    ``executor`` (:class:`liplab.parallel.Executor` on a cluster): one task per subject (its lip
    texture is built once, then its takes are inpainted); the frames are identical to the in-process run.
    """
    from liplab.dataset import Dataset

    params = params or InpaintParams()
    ds = Dataset.open(root)
    todo, skipped = plan(ds, subjects, takes)
    summary = Summary(skipped=skipped)
    if not todo:
        return summary
    # Refuse before any work when a reference is missing or an existing result would be overwritten.
    from liplab.dataset.convert import check_dataset_writable

    for sname, tnames in todo:
        subj = ds.subject(sname)
        check_reference(subj)
        check_dataset_writable(ds.root, sname, subj.dir / "frames_inpainted" / camera)
        if not overwrite:
            for tname in tnames:
                t = subj.take(tname)
                if KIND in t.asset_kinds(camera):
                    raise InputError(f"take {sname}/{tname} already has {KIND} assets for camera {camera} "
                                     f"(use --overwrite to replace them)")
    from liplab.parallel import Executor, Task

    # one task per subject (its lip texture is built once), in-process or on a cluster
    tasks = [Task(inpaint_subject_task, (str(ds.root), sname, list(tnames), camera, overwrite, params),
                  f"{sname} takes {', '.join(tnames)}") for sname, tnames in todo]
    with (executor or Executor()) as ex:
        for rows in ex.run(tasks, desc="inpaint"):
            summary.takes.extend(rows)
    return summary


def _inpaint_subject(subj, tnames, camera, overwrite, params, show_progress) -> list[tuple[str, str, int, float]]:
    ref = load_reference(subj, camera, params)
    log(f"subject {subj.name}: lip texture {ref.texture.atlas.width}x{ref.texture.atlas.height} texels from take "
        f"{ref.take} ({100 * ref.texture.coverage:.0f}% observed)")
    rows = []
    for tname in tnames:
        take = subj.take(tname)
        n, secs = inpaint_take(take, ref, camera=camera, overwrite=overwrite, params=params,
                               show_progress=show_progress)
        rows.append((subj.name, tname, n, secs))
        log(f"wrote {n} inpainted frames to {take.assets(camera, KIND)[0].parent} "
            f"({1000 * secs / max(n, 1):.0f} ms/frame)")
    return rows


def inpaint_subject_task(root: str, subject: str, takes: list[str], camera: str, overwrite: bool,
                         params: InpaintParams) -> list[tuple[str, str, int, float]]:
    """Worker task: one subject's lip texture, then its takes (each written atomically)."""
    from liplab.dataset import Dataset

    return _inpaint_subject(Dataset.open(root).subject(subject), takes, camera, overwrite, params, False)
