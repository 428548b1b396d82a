"""One capture take: a single crate layer ``<dataset>/<subject>/<take>.usdc``.

Layout (ARCHITECTURE §4)::

    /Take                              Xform, defaultPrim; liplab:categories (string[], one per frame)
    /Take/Capture/GroundTruth          Mesh, fixed topology, time-sampled points + extent (H_f)
    /Take/Capture/Cameras/<cam>        Camera; time-sampled assets liplab:frame, liplab:frameInpainted,
                                       liplab:contours; per-frame arrays (e.g. liplab:landmarks)
    /Take/Tracker/Coarse               Mesh (tracker topology), time-sampled points (C_f);
                                       liplab:pose (matrix4d per frame), liplab:weights
    /Take/Tracker/Corrected/<model>    Mesh, corrected output of a named model

Frame ``i`` (0-based, as every liplab API counts frames) is time code
``take.start + i``. Stage metadata (cm, Y up, fps, start/end, defaultPrim) is
authored on every save. All series of a take share one frame count.

The take is edited in memory (an anonymous layer) and written by
:meth:`Take.save` atomically: the previous file stays intact until the new one
is complete.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Iterable

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, Vt

from liplab.dataset import _vt
from liplab.dataset._layer import (author_stage_metadata, check_identifier, export_layer, open_layer,
                                   open_stage, path_lock)
from liplab.dataset._values import check_faces, read_static, resolve_asset, write_static, write_uv
from liplab.errors import InputError
from liplab.io_utils import file_identity, is_inside

MESH_PATHS = {
    "GroundTruth": "/Take/Capture/GroundTruth",
    "Coarse": "/Take/Tracker/Coarse",
    "Corrected/<model>": "/Take/Tracker/Corrected/<model>",
}
ASSET_KINDS = ("frame", "frameInpainted", "contours")
# Default folders (relative to the subject folder) for per-frame assets of each kind.
ASSET_DIRS = {"frame": "frames", "frameInpainted": "frames_inpainted", "contours": "contours"}
ASSET_SUFFIX = {"frame": ".png", "frameInpainted": ".png", "contours": ".exr"}
TAKE_FORMAT = "liplab-take"
TAKE_VERSION = 1


def mesh_path(which: str) -> Sdf.Path:
    """USD prim path of the mesh selected by ``which`` ("GroundTruth", "Coarse", "Corrected/<model>")."""
    if which in ("GroundTruth", "Coarse"):
        return Sdf.Path(MESH_PATHS[which])
    if isinstance(which, str) and which.startswith("Corrected/"):
        model = which.split("/", 1)[1]
        check_identifier(model, "model name")
        return Sdf.Path(f"/Take/Tracker/Corrected/{model}")
    raise InputError(f"unknown mesh {which!r}: use GroundTruth, Coarse or Corrected/<model>")


@contextlib.contextmanager
def take_lock(path: str | os.PathLike):
    """Exclusive writer lock of one take file (the same flock mechanism as the dataset and subject layers).

    Held around every :meth:`Take.save` (check, write, rename); a command that reads, modifies and writes
    a take (``liplab convert ... --add``) holds it from the read to the rename, so concurrent writers of
    one take run one after the other and both land. The lock is taken on the take file itself, or, while
    the take does not exist yet, on its folder (creations of one take are serialized too).
    """
    path = Path(path)
    with path_lock(path) as held:
        if held:
            yield
            return
    with path_lock(path.parent):
        yield


def _prim_path(prim: str) -> Sdf.Path:
    """``"Tracker/Coarse"`` -> ``/Take/Tracker/Coarse`` (``""`` is /Take itself)."""
    prim = (prim or "").strip("/")
    if prim.startswith("Take/"):
        prim = prim[5:]
    elif prim == "Take":
        prim = ""
    parts = [p for p in prim.split("/") if p]
    for p in parts:
        check_identifier(p, "prim name")
    return Sdf.Path("/Take" + "".join("/" + p for p in parts))


def _attr_name(name: str) -> str:
    check_identifier(name, "attribute name")
    return f"liplab:{name}"


class Take:
    """A take file, opened for reading and editing. Create with :meth:`Subject.create_take`, open with
    :meth:`Subject.take` or :meth:`Take.open`."""

    #: ``(path) -> (subject or None, dataset root)`` of a take file opened by path alone. The dataset module
    #: (:func:`liplab.dataset.dataset.find_take_context`) installs its lookup here: it sits above this module
    #: (it opens subjects, which open takes), so this module does not import it. The default: outside any
    #: dataset, confined to the take's own folder.
    find_context = staticmethod(lambda path: (None, Path(path).absolute().parent))

    def __init__(self, path: Path, layer: Sdf.Layer, *, subject=None, root: Path | None = None,
                 new: bool = False, overwrite: bool = False, disk: tuple | None = None):
        self.path = Path(path).absolute()
        # identity of the file this take was read from (None: new, or replacing a file not read): a save
        # refuses to overwrite a file another process rewrote meanwhile (no lost update)
        self._disk = disk
        self.subject = subject
        self.root = Path(root).resolve() if root is not None else self.path.parent.resolve()
        self._layer = layer
        self._stage = open_stage(layer)
        self._new = new
        self._overwrite = overwrite

    # ------------------------------------------------------------------ opening / saving
    @classmethod
    def create(cls, path: str | os.PathLike, *, fps: float, start: int = 0, overwrite: bool = False,
               subject=None, root: Path | None = None) -> "Take":
        """New, empty take that will be written to ``path`` on :meth:`save`."""
        path = Path(path)
        if path.suffix != ".usdc":
            raise InputError(f"take files are .usdc crate layers, got {path}")
        if path.exists() and not overwrite:
            raise InputError(f"take {path} already exists (use --overwrite to replace it)")
        fps = float(fps)
        if not np.isfinite(fps) or fps <= 0:
            raise InputError(f"take {path.stem}: fps must be a positive number, got {fps}")
        if int(start) != start:
            raise InputError(f"take {path.stem}: start frame must be an integer, got {start}")
        layer = Sdf.Layer.CreateAnonymous(f"{path.stem}.usdc")
        stage = open_stage(layer)
        root_prim = UsdGeom.Xform.Define(stage, "/Take").GetPrim()
        for p in ("/Take/Capture", "/Take/Capture/Cameras", "/Take/Tracker", "/Take/Tracker/Corrected"):
            UsdGeom.Xform.Define(stage, p)
        root_prim.CreateAttribute("liplab:format", Sdf.ValueTypeNames.String).Set(TAKE_FORMAT)
        root_prim.CreateAttribute("liplab:version", Sdf.ValueTypeNames.Int).Set(TAKE_VERSION)
        author_stage_metadata(stage, "Take", fps=fps, start=int(start), end=int(start))
        return cls(path, layer, subject=subject, root=root, new=True, overwrite=overwrite,
                   disk=file_identity(path))

    @classmethod
    def open(cls, path: str | os.PathLike, *, subject=None, root: Path | None = None) -> "Take":
        """Open an existing take file; InputError if missing, corrupt or not a liplab take.

        Without ``subject``/``root``, the dataset is found from ``dataset.usda`` one or two folders up
        (asset paths must stay inside it); a take outside any dataset is confined to its own folder.
        """
        path = Path(path)
        disk = file_identity(path)  # before reading: a rewrite during the read counts as a change
        layer = open_layer(path, "take file")
        prim = layer.GetPrimAtPath("/Take")
        if prim is None:
            raise InputError(f"{path} is not a liplab take (no /Take prim)")
        if subject is None and root is None:
            subject, root = cls.find_context(path)
        return cls(path, layer, subject=subject, root=root, disk=disk)

    def save(self) -> Path:
        """Write the take atomically (temporary file in the same folder, then rename)."""
        if not self.path.parent.is_dir():
            raise InputError(f"folder of take {self.name} does not exist: {self.path.parent}")
        with take_lock(self.path):
            now = file_identity(self.path)
            if self._new and not self._overwrite and now is not None:
                raise InputError(f"take {self.path} already exists (use --overwrite to replace it)")
            if now != self._disk:
                what = "created" if self._disk is None else "rewritten"
                raise InputError(f"take {self.path} was {what} by another process while this command ran; "
                                 f"nothing was written (run the command again)")
            n = self.num_frames
            author_stage_metadata(self._stage, "Take", fps=self.fps, start=self.start,
                                  end=self.start + max(n, 1) - 1)
            export_layer(self._layer, self.path, overwrite=True)
            self._disk = file_identity(self.path)
        self._new = False
        return self.path

    # ------------------------------------------------------------------ properties
    @property
    def name(self) -> str:
        return self.path.stem

    @property
    def stage(self) -> Usd.Stage:
        """The underlying stage (advanced use; prefer the typed methods)."""
        return self._stage

    @property
    def fps(self) -> float:
        return float(self._stage.GetTimeCodesPerSecond())

    @property
    def start(self) -> int:
        return int(round(self._stage.GetStartTimeCode()))

    @property
    def end(self) -> int:
        """Last frame's time code (inclusive)."""
        return self.start + max(self.num_frames, 1) - 1

    @property
    def num_frames(self) -> int:
        """Frame count: the longest time-sampled series authored in the take."""
        return max((n for _, n in self._series()), default=0)

    def _series(self, exclude: Iterable[Sdf.Path] = ()) -> list[tuple[Sdf.Path, int]]:
        """(attribute path, number of time samples) of every time-sampled attribute under /Take."""
        exclude = set(exclude)
        found = []
        root = self._layer.GetPrimAtPath("/Take")
        if root is None:
            return found
        stack = [root]
        while stack:
            spec = stack.pop()
            stack.extend(spec.nameChildren)
            for attr in spec.attributes:
                if attr.path in exclude:
                    continue
                n = self._layer.GetNumTimeSamplesForPath(attr.path)
                if n:
                    found.append((attr.path, n))
        return found

    def _check_frame_count(self, frames: int, what: str, replacing: Iterable[Sdf.Path] = ()) -> None:
        if frames <= 0:
            raise InputError(f"take {self.name}: {what} has no frames")
        others = self._series(exclude=replacing)
        if others:
            n = max(c for _, c in others)
            if n != frames:
                src = next(str(p) for p, c in others if c == n)
                raise InputError(f"take {self.name}: {what} has {frames} frames but the take has {n} "
                                 f"(from {src}); every series of a take must have the same frame count")

    def _times(self, attr_path: Sdf.Path, what: str) -> list[float]:
        times = self._layer.ListTimeSamplesForPath(attr_path)
        expected = [float(self.start + i) for i in range(len(times))]
        if list(times) != expected:
            raise InputError(f"take {self.name}: {what} is not sampled once per frame from frame "
                             f"{self.start} (time codes {times[0] if times else '-'}..)")
        return times

    # ------------------------------------------------------------------ meshes
    def meshes(self) -> list[str]:
        """``which`` strings of the meshes present (with points)."""
        out = []
        for which in ("GroundTruth", "Coarse"):
            if self._has_points(mesh_path(which)):
                out.append(which)
        corrected = self._stage.GetPrimAtPath("/Take/Tracker/Corrected")
        if corrected:
            for child in corrected.GetChildren():
                if self._has_points(child.GetPath()):
                    out.append(f"Corrected/{child.GetName()}")
        return out

    def _has_points(self, path: Sdf.Path) -> bool:
        return self._layer.GetAttributeAtPath(path.AppendProperty("points")) is not None

    def write_mesh(self, which: str, points: np.ndarray, faces: np.ndarray, *, uv: np.ndarray | None = None,
                   overwrite: bool = False) -> None:
        """Author a time-sampled triangle mesh.

        Args:
            which: "GroundTruth", "Coarse" or "Corrected/<model>".
            points: (F, V, 3) float vertex positions in cm, frame i at time code start + i.
            faces: (T, 3) int vertex indices (fixed topology, authored once).
            uv: optional (V, 2) per-vertex or (T, 3, 2) / (3T, 2) per-corner texture coordinates.
            overwrite: replace an existing mesh ``which``.
        """
        path = mesh_path(which)
        points = np.asarray(points)
        if points.ndim != 3 or points.shape[2] != 3 or points.shape[1] == 0:
            raise InputError(f"take {self.name}: {which} points must have shape (frames, V, 3), "
                             f"got {points.shape}")
        if not np.issubdtype(points.dtype, np.number):
            raise InputError(f"take {self.name}: {which} points must be numeric")
        pts = np.ascontiguousarray(points, dtype=np.float32)
        finite = np.isfinite(pts).all(axis=(1, 2))
        if not finite.all():
            bad = int(np.flatnonzero(~finite)[0])
            raise InputError(f"take {self.name}: {which} frame {bad} has NaN or Inf coordinates")
        F, V = pts.shape[:2]
        faces = check_faces(faces, V, f"take {self.name}: {which}")
        pts_path = path.AppendProperty("points")
        if self._has_points(path) and not overwrite:
            raise InputError(f"take {self.name}: mesh {which} already exists (use --overwrite to replace it)")
        self._check_frame_count(F, f"mesh {which}", replacing=[pts_path, path.AppendProperty("extent")])

        mesh = UsdGeom.Mesh.Define(self._stage, path)
        prim = mesh.GetPrim()
        for prop in ("points", "extent", "faceVertexCounts", "faceVertexIndices", "primvars:st",
                     "primvars:st:indices"):
            if prim.HasProperty(prop):
                prim.RemoveProperty(prop)
        mesh.CreateSubdivisionSchemeAttr().Set(UsdGeom.Tokens.none)  # triangles, not a subdiv cage
        mesh.CreateOrientationAttr().Set(UsdGeom.Tokens.rightHanded)
        mesh.CreateFaceVertexCountsAttr().Set(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
        mesh.CreateFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(faces.reshape(-1)))
        if uv is not None:
            write_uv(mesh, uv, V, len(faces), f"take {self.name}: {which}")
        pts_attr = mesh.CreatePointsAttr()
        ext_attr = mesh.CreateExtentAttr()
        extent = frame_extents(pts)
        start = self.start
        with Sdf.ChangeBlock():  # no per-sample change notification: ~4x faster
            for i in range(F):
                t = Usd.TimeCode(start + i)
                pts_attr.Set(Vt.Vec3fArray.FromNumpy(pts[i]), t)
                ext_attr.Set(Vt.Vec3fArray.FromNumpy(extent[i]), t)

    def read_mesh(self, which: str, start: int | None = None, stop: int | None = None) -> np.ndarray:
        """(frames, V, 3) float32 points of frames ``start..stop-1`` (0-based, relative to ``take.start``)."""
        path = mesh_path(which)
        pts_path = path.AppendProperty("points")
        n = self._layer.GetNumTimeSamplesForPath(pts_path)
        if n == 0:
            raise InputError(f"take {self.name} has no {which} mesh")
        a = 0 if start is None else int(start)
        b = n if stop is None else int(stop)
        if not 0 <= a < b <= n:
            raise InputError(f"take {self.name}: frames {a}..{b - 1} are outside {which}'s 0..{n - 1}")
        first = np.asarray(self._query(pts_path, a, which))
        out = np.empty((b - a,) + first.shape, dtype=np.float32)
        out[0] = first
        for k in range(1, b - a):
            v = np.asarray(self._query(pts_path, a + k, which))
            if v.shape != first.shape:
                raise InputError(f"take {self.name}: {which} frame {a + k} has {v.shape[0]} vertices, "
                                 f"expected {first.shape[0]}")
            out[k] = v
        return out

    def _query(self, attr_path: Sdf.Path, frame: int, what: str):
        v = self._layer.QueryTimeSample(attr_path, float(self.start + frame))
        if v is None:
            raise InputError(f"take {self.name}: {what} has no sample for frame {frame}")
        return v

    def read_faces(self, which: str) -> np.ndarray:
        """(T, 3) int32 triangle vertex indices of mesh ``which``."""
        mesh = UsdGeom.Mesh(self._stage.GetPrimAtPath(mesh_path(which)))
        if not mesh or not mesh.GetFaceVertexIndicesAttr().HasAuthoredValue():
            raise InputError(f"take {self.name} has no {which} mesh")
        counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get())
        idx = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(), dtype=np.int32)
        if counts.size == 0 or np.any(counts != 3) or idx.size != 3 * counts.size:
            raise InputError(f"take {self.name}: {which} is not a triangle mesh")
        return idx.reshape(-1, 3)

    def read_uv(self, which: str) -> np.ndarray | None:
        """Texture coordinates of ``which``: (V, 2) per vertex or (T, 3, 2) per corner, or None."""
        mesh = UsdGeom.Mesh(self._stage.GetPrimAtPath(mesh_path(which)))
        if not mesh:
            raise InputError(f"take {self.name} has no {which} mesh")
        pv = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("st")
        if not pv or not pv.HasAuthoredValue():
            return None
        st = np.asarray(pv.ComputeFlattened(), dtype=np.float32)
        if pv.GetInterpolation() == UsdGeom.Tokens.faceVarying:
            return st.reshape(-1, 3, 2)
        return st

    # ------------------------------------------------------------------ cameras and assets
    def cameras(self) -> list[str]:
        """Names of the camera prims under /Take/Capture/Cameras (calibrated or not)."""
        prim = self._stage.GetPrimAtPath("/Take/Capture/Cameras")
        return [c.GetName() for c in prim.GetChildren()] if prim else []

    def write_camera(self, cam) -> None:
        """Author (or update) ``cam`` (a :class:`~liplab.camera.PinholeCamera`) as a UsdGeom.Camera."""
        from liplab.dataset.cameras import camera_to_usd

        check_identifier(cam.name, "camera name")
        camera_to_usd(self._stage, f"/Take/Capture/Cameras/{cam.name}", cam)

    def read_camera(self, name: str):
        """:class:`~liplab.camera.PinholeCamera` of camera ``name``."""
        from liplab.dataset.cameras import camera_from_usd

        check_identifier(name, "camera name")
        prim = self._stage.GetPrimAtPath(f"/Take/Capture/Cameras/{name}")
        if not prim:
            raise InputError(f"take {self.name} has no camera {name!r} (has: {', '.join(self.cameras()) or 'none'})")
        return camera_from_usd(prim)

    def has_calibration(self, name: str) -> bool:
        prim = self._stage.GetPrimAtPath(f"/Take/Capture/Cameras/{name}")
        return bool(prim) and prim.GetTypeName() == "Camera"

    def default_asset_dir(self, cam: str, kind: str) -> Path:
        """Conventional folder for per-frame assets: ``<subject>/<frames|frames_inpainted|contours>/<cam>/<take>``."""
        _check_kind(kind)
        return self.path.parent / ASSET_DIRS[kind] / cam / self.name

    def default_asset_path(self, cam: str, kind: str, frame: int) -> Path:
        return self.default_asset_dir(cam, kind) / f"{frame:06d}{ASSET_SUFFIX[kind]}"

    def write_assets(self, cam: str, kind: str, paths: list) -> None:
        """Per-frame asset paths (one per frame) for camera ``cam``, stored relative to the take file."""
        _check_kind(kind)
        check_identifier(cam, "camera name")
        paths = [Path(p) for p in paths]
        prim_path = Sdf.Path(f"/Take/Capture/Cameras/{cam}")
        attr_path = prim_path.AppendProperty(f"liplab:{kind}")
        self._check_frame_count(len(paths), f"camera {cam} {kind} assets", replacing=[attr_path])
        base = self.path.parent
        rel = []
        for p in paths:
            full = p.absolute() if p.is_absolute() else (Path.cwd() / p)
            if not is_inside(full, self.root):
                raise InputError(f"asset {p} is outside the dataset root {self.root}")
            r = Path(os.path.relpath(full.resolve(), base.resolve())).as_posix()
            rel.append(r if r.startswith("../") else "./" + r)
        prim = self._stage.GetPrimAtPath(prim_path)
        if not prim:
            prim = self._stage.DefinePrim(prim_path)
        if prim.HasProperty(f"liplab:{kind}"):
            prim.RemoveProperty(f"liplab:{kind}")
        attr = prim.CreateAttribute(f"liplab:{kind}", Sdf.ValueTypeNames.Asset)
        with Sdf.ChangeBlock():
            for i, r in enumerate(rel):
                attr.Set(Sdf.AssetPath(r), Usd.TimeCode(self.start + i))

    def asset_kinds(self, cam: str) -> list[str]:
        """Asset kinds present for camera ``cam``."""
        return [k for k in ASSET_KINDS if self._layer.GetNumTimeSamplesForPath(
            Sdf.Path(f"/Take/Capture/Cameras/{cam}.liplab:{k}"))]

    def asset_strings(self, cam: str, kind: str) -> list[str]:
        """Asset paths of ``cam``/``kind`` exactly as authored (relative to the take file)."""
        _check_kind(kind)
        check_identifier(cam, "camera name")
        attr_path = Sdf.Path(f"/Take/Capture/Cameras/{cam}.liplab:{kind}")
        if not self._layer.GetNumTimeSamplesForPath(attr_path):
            raise InputError(f"take {self.name}: camera {cam} has no {kind} assets")
        times = self._times(attr_path, f"camera {cam} {kind} assets")
        return [self._layer.QueryTimeSample(attr_path, t).path for t in times]

    def assets(self, cam: str, kind: str) -> list[Path]:
        """Absolute paths of the per-frame assets of ``cam``/``kind``; InputError if one escapes the root."""
        base = self.path.parent
        return [resolve_asset(s, base, self.root) for s in self.asset_strings(cam, kind)]

    # ------------------------------------------------------------------ generic data
    def write_frame_data(self, prim: str, name: str, values: np.ndarray, *, allow_nan: bool = False) -> None:
        """Time-sampled per-frame array ``liplab:<name>`` on ``/Take/<prim>``; ``values`` is (F, ...).

        (F, 4, 4) float64 arrays (poses, column-vector convention) are stored as USD ``matrix4d``
        samples (transposed to USD's row-vector convention); everything else as flat typed arrays
        with the exact dtype and per-frame shape in customData.
        """
        path = _prim_path(prim)
        aname = _attr_name(name)
        values = np.asarray(values)
        if values.ndim < 1:
            raise InputError(f"take {self.name}: {name} must have a leading frame axis")
        # NaN may mark a per-frame failure (e.g. landmarks of a frame the detector missed) when allowed
        bad_values = np.isinf(values) if allow_nan else ~np.isfinite(values)
        if np.issubdtype(values.dtype, np.floating) and bad_values.any():
            bad = int(np.flatnonzero(bad_values.reshape(len(values), -1).any(axis=1))[0])
            raise InputError(f"take {self.name}: {prim}/{name} frame {bad} has NaN or Inf values")
        attr_path = path.AppendProperty(aname)
        self._check_frame_count(len(values), f"{prim}/{name}", replacing=[attr_path])
        usd_prim = self._stage.GetPrimAtPath(path) or self._stage.DefinePrim(path)
        if usd_prim.HasProperty(aname):
            usd_prim.RemoveProperty(aname)
        start = self.start
        if values.shape[1:] == (4, 4) and values.dtype == np.float64:
            attr = usd_prim.CreateAttribute(aname, Sdf.ValueTypeNames.Matrix4d)
            with Sdf.ChangeBlock():
                for i, m in enumerate(values):
                    attr.Set(Gf.Matrix4d(m.T.tolist()), Usd.TimeCode(start + i))
        else:
            type_name, vt_cls, store = _vt.storage_for(values.dtype, f"{prim}/{name}")
            attr = usd_prim.CreateAttribute(aname, type_name)
            with Sdf.ChangeBlock():
                for i in range(len(values)):
                    attr.Set(_vt.to_vt(values[i], vt_cls, store), Usd.TimeCode(start + i))
        _vt.tag(attr, values.dtype, values.shape[1:])

    def read_frame_data(self, prim: str, name: str) -> np.ndarray:
        """(F, ...) array written by :meth:`write_frame_data`, exact dtype and shape."""
        path = _prim_path(prim)
        attr = self._stage.GetAttributeAtPath(path.AppendProperty(_attr_name(name)))
        if not attr or not attr.GetNumTimeSamples():
            raise InputError(f"take {self.name} has no per-frame data {prim}/{name}")
        dtype, shape = _vt.read_tag(attr)
        times = self._times(attr.GetPath(), f"{prim}/{name}")
        is_matrix = attr.GetTypeName() == Sdf.ValueTypeNames.Matrix4d
        if is_matrix:
            dtype, shape = np.dtype(np.float64), (4, 4)
        if shape is None:  # foreign attribute: infer from the first sample
            shape = np.asarray(self._layer.QueryTimeSample(attr.GetPath(), times[0])).shape
        out = np.empty((len(times),) + tuple(shape), dtype=dtype)
        for i, t in enumerate(times):
            v = self._layer.QueryTimeSample(attr.GetPath(), t)
            out[i] = np.array(v).T if is_matrix else _vt.from_vt(v, dtype, shape)
        return out

    def frame_data(self, prim: str) -> list[str]:
        """Names of the time-sampled liplab: arrays on ``/Take/<prim>`` (assets excluded)."""
        p = self._stage.GetPrimAtPath(_prim_path(prim))
        if not p:
            return []
        return [a.GetName()[len("liplab:"):] for a in p.GetAttributes()
                if a.GetName().startswith("liplab:") and a.GetNumTimeSamples()
                and a.GetTypeName() != Sdf.ValueTypeNames.Asset]

    def write_attribute(self, prim: str, name: str, value) -> None:
        """Static liplab:<name> metadata on ``/Take/<prim>``: str, bool, int, float, dict/list (JSON) or array."""
        path = _prim_path(prim)
        usd_prim = self._stage.GetPrimAtPath(path) or self._stage.DefinePrim(path)
        write_static(usd_prim, _attr_name(name), value, f"take {self.name}: {prim}/{name}")

    def read_attribute(self, prim: str, name: str):
        """Value written by :meth:`write_attribute`; InputError if absent."""
        attr = self._stage.GetAttributeAtPath(_prim_path(prim).AppendProperty(_attr_name(name)))
        if not attr or not attr.HasAuthoredValue():
            raise InputError(f"take {self.name} has no attribute {prim}/{name}")
        return read_static(attr)

    def categories(self) -> list[str] | None:
        """Per-frame category labels (e.g. "rolling", "pucker"), or None when not set."""
        attr = self._stage.GetAttributeAtPath("/Take.liplab:categories")
        if not attr or not attr.HasAuthoredValue():
            return None
        return [str(s) for s in attr.Get()]

    def set_categories(self, labels: list[str]) -> None:
        labels = [str(s) for s in labels]
        n = self.num_frames
        if n and len(labels) != n:
            raise InputError(f"take {self.name}: {len(labels)} category labels for {n} frames")
        attr = self._stage.GetPrimAtPath("/Take").CreateAttribute("liplab:categories",
                                                                  Sdf.ValueTypeNames.StringArray)
        attr.Set(Vt.StringArray(labels))

    def __repr__(self) -> str:
        return f"Take({self.path}, frames={self.num_frames}, fps={self.fps:g}, meshes={self.meshes()})"


# ---------------------------------------------------------------------- helpers shared with Subject
def frame_extents(pts: np.ndarray) -> np.ndarray:
    """(F, 2, 3) per-frame bounding boxes [min, max] of (F, V, 3) points.

    Reduced one coordinate at a time: numpy's reduction over the middle axis of an (F, V, 3) array
    runs a length-3 inner loop and is ~15x slower.
    """
    lo = np.stack([pts[:, :, k].min(axis=1) for k in range(3)], axis=1)
    hi = np.stack([pts[:, :, k].max(axis=1) for k in range(3)], axis=1)
    return np.ascontiguousarray(np.stack([lo, hi], axis=1), dtype=np.float32)


def zero_area_triangles(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Indices of the triangles of (V, 3) ``points`` with (numerically) zero area: coincident or
    collinear corners, relative to the mesh's size."""
    p = np.asarray(points, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    a, b, c = p[f[:, 0]], p[f[:, 1]], p[f[:, 2]]
    area2 = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    diag = float(np.linalg.norm(p.max(0) - p.min(0))) if len(p) else 0.0
    return np.flatnonzero(area2 <= 1e-12 * max(diag, 1e-30) ** 2)


def check_areas(points: np.ndarray, faces: np.ndarray, what: str) -> None:
    """InputError when a triangle of the (V, 3) frame ``points`` has zero area."""
    bad = zero_area_triangles(points, faces)
    if bad.size:
        t = int(bad[0])
        raise InputError(f"{what}: {bad.size} degenerate triangle(s) with zero area (first: triangle {t}, "
                         f"vertices {np.asarray(faces)[t].tolist()})")


def pose_problem(poses) -> str | None:
    """Why ``poses`` are not (F, 4, 4) similarity transforms (uniform scale x rotation, translation,
    last row 0 0 0 1), or None. The correction inverts them per frame."""
    m = np.asarray(poses)
    if m.ndim != 3 or m.shape[1:] != (4, 4):
        return f"must have shape (frames, 4, 4), got {m.shape}"
    if not np.issubdtype(m.dtype, np.number) or np.issubdtype(m.dtype, np.complexfloating):
        return "must be numeric"
    m = m.astype(np.float64)
    finite = np.isfinite(m).all(axis=(1, 2))
    if not finite.all():
        return f"frame {int(np.flatnonzero(~finite)[0])} has NaN or Inf values"
    bottom = np.abs(m[:, 3, :] - [0, 0, 0, 1]).max(axis=1) > 1e-6
    if bottom.any():
        return f"frame {int(np.flatnonzero(bottom)[0])}: the last row must be 0 0 0 1"
    A = m[:, :3, :3]
    det = np.linalg.det(A)
    bad = ~(det > 1e-12)
    if bad.any():
        f = int(np.flatnonzero(bad)[0])
        return f"frame {f} is singular or mirrored (determinant {det[f]:.3g}); expected scale x rotation"
    R = A / np.cbrt(det)[:, None, None]
    err = np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2))
    if (err > 1e-3).any():
        f = int(np.flatnonzero(err > 1e-3)[0])
        return f"frame {f} is not a similarity transform (uniform scale x rotation; |RR^T - I| = {err[f]:.2g})"
    return None


def _check_kind(kind: str) -> None:
    if kind not in ASSET_KINDS:
        raise InputError(f"unknown asset kind {kind!r}: use one of {', '.join(ASSET_KINDS)}")
