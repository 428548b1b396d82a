"""What ``liplab export`` exports: the take, its meshes, the plate camera, the per-frame points and the error
maps, all read and checked before anything is written (:mod:`liplab.dataset.export`).

The error of a vertex (``error_map=True``) is

* ``correspondence``: the distance to its corresponding truth point, when the subject has a registration
  embedding (subject array group ``correspondence`` with ``tri`` (V,) and ``bary`` (V, 3): the triangle of
  the truth topology and the barycentric coordinates of every tracker vertex);
* ``surface``: otherwise the distance to the truth *surface* of the same frame (Open3D
  ``RaycastingScene.compute_distance``), which needs no correspondence. It is a lower bound of the
  correspondence error (sliding along the surface is free).

Colours come from a matplotlib colour map (viridis), decoded from sRGB to linear (USD colours are linear).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from liplab.errors import InputError
from liplab.log import progress

__all__ = ["WHAT_CHOICES", "ERROR_METRICS", "COLORMAP", "CORRESPONDENCE_GROUP", "open_take", "take_label",
           "select_meshes", "plate_camera", "Series", "read_series", "error_maps", "subject_correspondence",
           "correspondence_error", "surface_distance", "error_colors", "auto_error_range"]

WHAT_CHOICES = ("base", "corrected", "truth")
ERROR_METRICS = ("auto", "correspondence", "surface")
COLORMAP = "viridis"
CORRESPONDENCE_GROUP = "correspondence"


# ---------------------------------------------------------------------- the take and its meshes
def open_take(spec) -> "Take":  # noqa: F821 - liplab.dataset.take.Take
    """The take named by ``DATASET/SUBJECT/TAKE`` (folders) or a take file ``.../<take>.usdc``."""
    from liplab.dataset import Dataset, Take

    p = Path(spec)
    if p.suffix == ".usdc":
        if not p.is_file():
            raise InputError(f"take file not found: {p}")
        return Take.open(p)
    if len(p.parts) < 3:
        raise InputError(f"{spec}: expected DATASET/SUBJECT/TAKE or a take file (.usdc)")
    root = p.parent.parent
    if not (root / "dataset.usda").is_file():
        if p.with_suffix(".usdc").is_file():
            return Take.open(p.with_suffix(".usdc"))
        raise InputError(f"{spec}: {root} is not a liplab dataset (no dataset.usda); "
                         f"expected DATASET/SUBJECT/TAKE or a take file (.usdc)")
    return Dataset.open(root).subject(p.parent.name).take(p.name)


def take_label(take) -> str:
    return f"{take.subject.name}/{take.name}" if take.subject is not None else take.name


def select_meshes(take, what=None, model: str | None = None) -> list[str]:
    """``which`` strings to export for ``what`` (subset of base, corrected, truth; None = all present).

    ``model`` narrows (and implies) the corrected meshes. InputError when a requested mesh is missing.
    """
    present = take.meshes()
    corrected = [w for w in present if w.startswith("Corrected/")]
    label = take_label(take)
    have = ", ".join(present) or "no meshes"
    if isinstance(what, str):
        what = [w.strip() for w in what.split(",") if w.strip()]
    explicit = what is not None
    if what is None:
        what = list(WHAT_CHOICES)
    what = list(dict.fromkeys(what))
    for w in what:
        if w not in WHAT_CHOICES:
            raise InputError(f"unknown mesh kind {w!r} in --what: use {', '.join(WHAT_CHOICES)}")
    if model is not None:
        from liplab.dataset.take import mesh_path

        mesh_path(f"Corrected/{model}")  # checks the name
        if f"Corrected/{model}" not in corrected:
            models = ", ".join(w.split("/", 1)[1] for w in corrected) or "none"
            raise InputError(f"take {label} has no corrected mesh of model {model!r} (models: {models})")
        if "corrected" not in what:
            if explicit:
                raise InputError("--model selects a corrected mesh: add 'corrected' to --what")
            what.append("corrected")
    out = []
    for w in ("truth", "base", "corrected"):
        if w not in what:
            continue
        if w == "truth":
            found = ["GroundTruth"] if "GroundTruth" in present else []
        elif w == "base":
            found = ["Coarse"] if "Coarse" in present else []
        else:
            found = [f"Corrected/{model}"] if model is not None else corrected
        if not found and explicit:
            name = {"truth": "GroundTruth (truth)", "base": "Coarse (base tracker)",
                    "corrected": "Corrected/<model>"}[w]
            raise InputError(f"take {label} has no {name} mesh to export (it has: {have})")
        out += found
    if not out:
        raise InputError(f"take {label} has no mesh to export")
    return out


def plate_camera(take, plate) -> str:
    with_frames = [c for c in take.cameras() if "frame" in take.asset_kinds(c) and take.has_calibration(c)]
    label = take_label(take)
    if plate is True or plate == "":
        if "mono" in with_frames:
            return "mono"
        if len(with_frames) == 1:
            return with_frames[0]
        if not with_frames:
            raise InputError(f"take {label} has no calibrated camera with frames for --plate")
        raise InputError(f"take {label}: several cameras have frames ({', '.join(with_frames)}); "
                         f"name one with --plate CAM")
    if plate not in take.cameras():
        raise InputError(f"take {label} has no camera {plate!r} for --plate (has: {', '.join(take.cameras())})")
    if plate not in with_frames:
        raise InputError(f"take {label}: camera {plate} has no calibrated frames for --plate")
    return plate


# ---------------------------------------------------------------------- the points
class Series:
    """One mesh of the take: topology, UVs and its per-frame points as the take's own USD arrays.

    The arrays (``vt``) are passed to the export unchanged: VtArrays share their buffers, so authoring
    them costs no copy (and no page faults) at all; ``views`` are zero-copy read-only numpy views.
    """

    def __init__(self, which, faces, uv, vt, label):
        self.which, self.faces, self.uv, self.vt = which, faces, uv, vt
        self.views = [np.asarray(v) for v in vt]
        self.V = len(self.views[0])
        bad = next((i for i, v in enumerate(self.views) if v.shape != (self.V, 3)), None)
        if bad is not None:
            raise InputError(f"take {label}: {which} frame {bad} has {len(self.views[bad])} vertices, "
                             f"frame 0 has {self.V}")
        if faces.max() >= self.V:
            raise InputError(f"take {label}: {which} faces index vertex {faces.max()}, it has {self.V}")

    def points(self) -> np.ndarray:
        """(F, V, 3) float32 copy of every frame."""
        return np.stack(self.views)


def read_series(take, which: str, F: int, label: str) -> Series:
    from pxr import Usd

    from liplab.dataset.take import mesh_path

    faces, uv = take.read_faces(which), take.read_uv(which)
    attr = take.stage.GetAttributeAtPath(mesh_path(which).AppendProperty("points"))
    times = attr.GetTimeSamples() if attr else []
    if [float(take.start + i) for i in range(F)] != list(times):
        raise InputError(f"take {label}: {which} is not sampled once per frame at time codes "
                         f"{take.start}..{take.start + F - 1} ({len(times)} samples)")
    return Series(which, faces, uv, [attr.Get(Usd.TimeCode(t)) for t in times], label)


# ---------------------------------------------------------------------- error maps
def error_maps(take, meshes, series, error_metric, label) -> dict:
    """{which: ((F, V) error in cm, metric)} for the base/corrected meshes among ``meshes``."""
    targets = [w for w in meshes if w != "GroundTruth"]
    if "GroundTruth" not in take.meshes():
        raise InputError(f"take {label} has no GroundTruth mesh: an error map needs the truth")
    if not targets:
        others = [w for w in take.meshes() if w != "GroundTruth"]
        if others:
            raise InputError(f"--error-map colours base or corrected meshes by their error: add one of "
                             f"{', '.join(others)} to the export (--what)")
        raise InputError(f"take {label} has no base or corrected mesh to colour with --error-map "
                         f"(it has: {', '.join(take.meshes())})")
    truth = series["GroundTruth"].points() if "GroundTruth" in series else take.read_mesh("GroundTruth")
    tfaces = series["GroundTruth"].faces if "GroundTruth" in series else take.read_faces("GroundTruth")
    if truth.shape[0] != take.num_frames:
        raise InputError(f"take {label}: GroundTruth has {truth.shape[0]} frames, the take has {take.num_frames}")
    corr = subject_correspondence(take, tfaces, error_metric == "correspondence", label) \
        if error_metric != "surface" else None
    out = {}
    for w in targets:
        pts = series[w].points()
        if corr is not None and len(corr[0]) == pts.shape[1]:
            out[w] = (correspondence_error(pts, truth, tfaces, *corr), "correspondence")
        elif error_metric == "correspondence":
            raise InputError(f"take {label}: the subject's correspondence has {len(corr[0])} vertices, "
                             f"{w} has {pts.shape[1]}")
        else:
            out[w] = (surface_distance(pts, truth, tfaces), "surface")
    return out


def subject_correspondence(take, truth_faces, required: bool, label):
    """(tri, bary) of the subject's registration embedding, or None when absent (InputError if required)."""
    subj = take.subject
    if subj is None or CORRESPONDENCE_GROUP not in subj.array_groups():
        if required:
            raise InputError(f"take {label}: the subject has no registration embedding (array group "
                             f"'{CORRESPONDENCE_GROUP}'); use --error-metric surface")
        return None
    arrays = subj.read_arrays(CORRESPONDENCE_GROUP)
    if "tri" not in arrays or "bary" not in arrays:
        if required:
            raise InputError(f"subject {subj.name}: array group '{CORRESPONDENCE_GROUP}' lacks tri/bary")
        return None
    tri = np.asarray(arrays["tri"]).astype(np.int64).reshape(-1)
    bary = np.asarray(arrays["bary"], dtype=np.float64)
    if bary.shape != (len(tri), 3) or (len(tri) and (tri.min() < 0 or tri.max() >= len(truth_faces))):
        raise InputError(f"subject {subj.name}: correspondence tri/bary do not match the truth topology "
                         f"({len(truth_faces)} triangles)")
    return tri, bary


def correspondence_error(points: np.ndarray, truth: np.ndarray, truth_faces: np.ndarray, tri: np.ndarray,
                         bary: np.ndarray) -> np.ndarray:
    """(F, V) cm distance of every vertex to its corresponding truth point.

    Args:
        points: (F, V, 3) mesh (tracker topology), cm.
        truth: (F, Vh, 3) truth points of the same frames, cm; truth_faces (Th, 3).
        tri: (V,) truth triangle of each vertex; bary: (V, 3) barycentric coordinates in it.
    """
    corners = truth_faces[tri]  # (V, 3)
    out = np.empty(points.shape[:2], np.float32)
    for a in range(0, len(points), 256):  # bounded memory: (256, V, 3, 3) at a time
        H = np.einsum("fvkc,vk->fvc", truth[a:a + 256][:, corners], bary)
        out[a:a + 256] = np.linalg.norm(points[a:a + 256] - H, axis=-1)
    return out


def surface_distance(points: np.ndarray, truth: np.ndarray, truth_faces: np.ndarray) -> np.ndarray:
    """(F, V) cm distance of every vertex of ``points`` (F, V, 3) to the truth surface of its frame."""
    import open3d as o3d

    tris = o3d.core.Tensor(np.ascontiguousarray(truth_faces, dtype=np.uint32))
    out = np.empty(points.shape[:2], np.float32)
    for f in progress(range(len(points)), desc="error map", total=len(points)):
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(truth[f], dtype=np.float32)), tris)
        q = o3d.core.Tensor(np.ascontiguousarray(points[f], dtype=np.float32))
        out[f] = scene.compute_distance(q).numpy()
    return out


def error_colors(err: np.ndarray, vmax: float, cmap: str = COLORMAP) -> np.ndarray:
    """(..., 3) float32 *linear* RGB of errors ``err`` (cm) mapped over [0, vmax] by a matplotlib map.

    Same lookup as ``matplotlib.colormaps[cmap](err / vmax)`` (its 256-entry table, floor(x * 256)),
    then decoded from sRGB: USD colours are linear.
    """
    import matplotlib

    from liplab.colour import srgb_to_linear

    m = matplotlib.colormaps[cmap]
    lut = srgb_to_linear(m(np.arange(m.N))[:, :3]).astype(np.float32)
    x = np.asarray(err, dtype=np.float64) * (1.0 / vmax)
    idx = np.clip(np.floor(x * m.N), 0, m.N - 1).astype(np.intp)
    return lut[idx]


def auto_error_range(errors: list[np.ndarray]) -> float:
    """Upper end of the colour range (cm): the 99th percentile of all errors (at least 1e-4 cm), rounded
    up to 2 significant digits; 0.1 cm when every error is 0."""
    allv = np.concatenate([e.reshape(-1) for e in errors]) if errors else np.zeros(1)
    v = float(np.percentile(allv, 99.0)) if allv.size else 0.0
    if not np.isfinite(v) or v <= 0:
        return 0.1
    v = max(v, 1e-4)  # below a micrometre the colours would only show float noise
    mag = 10.0 ** (np.floor(np.log10(v)) - 1)
    return float(np.ceil(v / mag - 1e-9) * mag)
