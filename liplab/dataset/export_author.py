"""Authoring the stage of ``liplab export`` in memory: meshes, their per-frame samples (in the main layer or in
value clips), cameras and the image plate (:mod:`liplab.dataset.export` has the layout).

Normals and extents are computed by worker threads a few blocks of frames ahead of the thread that authors
them (:class:`liplab.geometry.mesh.NormalsKernel`), and the take's own point arrays are authored as they are
(USD arrays share their buffers): a 3,000-frame take of a 10,000-vertex mesh exports in about 3 CPU-seconds
(``liplab bench export``). Clip layers, their manifest and the plate frames go to the staged sidecar folders
of the export's :class:`liplab.io_utils.UnitWriter`; the root layer is written by
:mod:`liplab.dataset.export_write`.
"""

from __future__ import annotations

import collections
import shutil
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from liplab.dataset._layer import author_stage_metadata, open_stage, write_layer
from liplab.dataset.export_select import COLORMAP, error_colors, take_label
from liplab.errors import InputError
from liplab.geometry.mesh import NormalsKernel, normals_block
from liplab.log import progress

__all__ = ["ROOT", "GEOMETRY", "CAMERAS", "PLATE", "EXPORT_FORMAT", "EXPORT_VERSION", "MESH_COLORS",
           "export_prim_name", "build_stage"]

ROOT = "/Take"
GEOMETRY = "/Take/Geometry"
CAMERAS = "/Take/Cameras"
PLATE = "/Take/Plate"
EXPORT_FORMAT = "liplab-export"  # /Take.liplab:format of an export (a take says "liplab-take")
EXPORT_VERSION = 1
# constant display colours (linear RGB) when no error map is authored
MESH_COLORS = {"GroundTruth": (0.6, 0.6, 0.6), "Coarse": (0.8, 0.35, 0.08), "Corrected": (0.1, 0.35, 0.8)}


def export_prim_name(which: str) -> str:
    """Prim name of mesh ``which`` under /Take/Geometry ("Corrected/rbf" -> "Corrected_rbf")."""
    return which.replace("/", "_")


def define_export_root(stage, take):
    """The /Take root prim of an export (an assembly) carrying where it came from: dataset, subject,
    take, export format and version. Returns the prim."""
    from pxr import Kind, Sdf, Usd, UsdGeom

    root = UsdGeom.Xform.Define(stage, ROOT).GetPrim()
    Usd.ModelAPI(root).SetKind(Kind.Tokens.assembly)
    if take.subject is not None:
        root.CreateAttribute("liplab:dataset", Sdf.ValueTypeNames.String).Set(take.subject.dataset.root.name)
        root.CreateAttribute("liplab:subject", Sdf.ValueTypeNames.String).Set(take.subject.name)
    root.CreateAttribute("liplab:take", Sdf.ValueTypeNames.String).Set(take.name)
    root.CreateAttribute("liplab:format", Sdf.ValueTypeNames.String).Set(EXPORT_FORMAT)
    root.CreateAttribute("liplab:version", Sdf.ValueTypeNames.Int).Set(EXPORT_VERSION)
    return root


def build_stage(take, series, errors, vmax, metric, cam_objs, normals, clips, sidecars, stem, plate_cam,
                 plate_files, result, workers):
    """The export's root layer; the clip layers and plate frames go to the staged sidecar folders
    ``sidecars[kind] = (folder to fill, final name)``, referenced by their final names."""
    from pxr import Kind, Sdf, Usd, UsdGeom, Vt

    from liplab.dataset.cameras import camera_to_usd

    F, start = result.frames, result.start
    layer = Sdf.Layer.CreateAnonymous(f"{stem}.usdc")
    stage = open_stage(layer)
    root = define_export_root(stage, take)
    geom = UsdGeom.Xform.Define(stage, GEOMETRY).GetPrim()
    Usd.ModelAPI(geom).SetKind(Kind.Tokens.component)
    author_stage_metadata(stage, "Take", fps=take.fps, start=start, end=start + F - 1)
    custom = {"liplab:exporter": "liplab export", "liplab:take": take_label(take)}
    if vmax is not None:
        custom.update({"liplab:errorRangeCm": Vt.FloatArray([0.0, vmax]), "liplab:errorColormap": COLORMAP,
                       "liplab:errorMetric": metric})
    layer.customLayerData = custom

    # ---- static mesh data in the main layer; time-sampled attributes declared here, values per chunk
    decls = {}
    for which, s in series.items():
        path = f"{GEOMETRY}/{export_prim_name(which)}"
        mesh = UsdGeom.Mesh.Define(stage, path)
        prim = mesh.GetPrim()
        faces = s.faces
        mesh.CreateSubdivisionSchemeAttr().Set(UsdGeom.Tokens.none)
        mesh.CreateOrientationAttr().Set(UsdGeom.Tokens.rightHanded)
        mesh.CreateFaceVertexCountsAttr().Set(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
        mesh.CreateFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(np.ascontiguousarray(faces.reshape(-1))))
        prim.CreateAttribute("liplab:which", Sdf.ValueTypeNames.String).Set(which)
        pv_api = UsdGeom.PrimvarsAPI(mesh)
        uv = s.uv
        if uv is not None:
            interp = UsdGeom.Tokens.faceVarying if uv.ndim == 3 else UsdGeom.Tokens.vertex
            pv_api.CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray, interp).Set(
                Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(uv.reshape(-1, 2), dtype=np.float32)))
        attrs = {"points": mesh.CreatePointsAttr(), "extent": mesh.CreateExtentAttr()}
        if normals:
            attrs["normals"] = mesh.CreateNormalsAttr()
            mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
        color = pv_api.CreatePrimvar("displayColor", Sdf.ValueTypeNames.Color3fArray)
        if which in errors:
            color.SetInterpolation(UsdGeom.Tokens.vertex)
            attrs["primvars:displayColor"] = color.GetAttr()
            err_pv = pv_api.CreatePrimvar("liplab:errorCm", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex)
            attrs["primvars:liplab:errorCm"] = err_pv.GetAttr()
            prim.CreateAttribute("liplab:errorRangeCm", Sdf.ValueTypeNames.Float2).Set((0.0, vmax))
            prim.CreateAttribute("liplab:errorColormap", Sdf.ValueTypeNames.String).Set(COLORMAP)
            prim.CreateAttribute("liplab:errorMetric", Sdf.ValueTypeNames.String).Set(errors[which][1])
        else:
            color.SetInterpolation(UsdGeom.Tokens.constant)
            color.Set(Vt.Vec3fArray([MESH_COLORS[which.split("/")[0]]]))
        decls[which] = {name: (a.GetName(), a.GetTypeName()) for name, a in attrs.items()}

    # ---- per-frame values: main layer, or one clip layer per chunk of `clips` frames
    chunk = clips if clips else F
    clip_dir, clip_name = sidecars.get("clips", (None, None))
    clip_paths = []
    if clips:
        clip_dir.mkdir()
    pool = ThreadPoolExecutor(max_workers=max(1, workers))
    try:
        # extents and normals are computed by the workers, block by block, while this thread authors
        pipe = _Pipeline(pool, series, chunk, normals, result.label, lookahead=2 * max(1, workers) + 2)
        for k, a in enumerate(range(0, F, chunk)):
            b = min(F, a + chunk)
            if clips:
                clip_layer = Sdf.Layer.CreateAnonymous(f"clip_{k:04d}.usdc")
                target = open_stage(clip_layer)
            else:
                target = stage
            for which, s in series.items():
                path = f"{GEOMETRY}/{export_prim_name(which)}"
                prim = target.GetPrimAtPath(path) if not clips else target.OverridePrim(path)
                for a2, ext, nrm in pipe.blocks(which, b):
                    b2 = a2 + len(ext)
                    values = {"points": s.vt[a2:b2], "extent": ext}
                    if nrm is not None:
                        values["normals"] = nrm
                    if which in errors:
                        err = errors[which][0][a2:b2]
                        values["primvars:displayColor"] = error_colors(err, vmax)
                        values["primvars:liplab:errorCm"] = np.ascontiguousarray(err, np.float32)
                    _author_samples(prim, decls[which], values, start + a2)
            if clips:
                name = f"clip_{k:04d}.usdc"
                write_layer(target.GetRootLayer(), clip_dir / name)
                clip_paths.append(f"./{clip_name}/{name}")
                del target, prim
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    if clips:
        _write_manifest(clip_dir, clip_paths)
        result.clips = len(clip_paths)

    # ---- cameras and plate
    if cam_objs:
        UsdGeom.Xform.Define(stage, CAMERAS)
        for name, cam in cam_objs.items():
            camera_to_usd(stage, f"{CAMERAS}/{name}", cam)
    if plate_cam is not None:
        plate_dir, plate_name = sidecars["plate"]
        _author_plate(stage, cam_objs[plate_cam], series, plate_files, plate_dir, f"./{plate_name}", start)
    layer = stage.GetRootLayer()
    del stage, geom, root
    if clips:
        _author_clip_metadata(layer, clip_paths, chunk, start, F, clip_name)
    return layer


class _Pipeline:
    """Extents (and normals) of every exported mesh, block by block, computed by a thread pool a few
    blocks ahead of the thread that authors them.

    Blocks are submitted in exactly the order they are authored (clip by clip, mesh by mesh), at most
    ``lookahead`` at a time, and normal buffers are recycled once authored: memory stays bounded and a
    3,000-frame take does not fault in a fresh gigabyte for its normals.
    """

    def __init__(self, pool, series: dict, chunk: int, normals: bool, label: str, lookahead: int):
        self.pool, self.series, self.normals, self.label = pool, series, normals, label
        self.kernels = {w: NormalsKernel(s.faces, s.V, normals_block(len(s.faces))) for w, s in series.items()}
        F = len(next(iter(series.values())).views)
        self.order = collections.deque(
            (w, a, min(a + self.kernels[w].C, c0 + chunk, F))  # blocks never straddle a clip boundary
            for c0 in range(0, F, chunk) for w in series
            for a in range(c0, min(c0 + chunk, F), self.kernels[w].C))
        self.free = {w: [] for w in series}
        self.pending = collections.deque()
        for _ in range(max(1, lookahead)):
            self._submit()

    def _submit(self) -> None:
        if not self.order:
            return
        w, a, b = self.order.popleft()
        buf = None
        if self.normals:
            k = self.kernels[w]
            buf = self.free[w].pop() if self.free[w] else np.empty((k.C, k.V, 3), np.float32)
        self.pending.append((w, a, buf, self.pool.submit(self._run, w, a, b, buf)))

    def _run(self, which: str, a: int, b: int, buf):
        views = self.series[which].views[a:b]
        for i, v in enumerate(views):  # the take's own arrays: refuse NaN/Inf instead of exporting them
            if not np.isfinite(v).all():
                raise InputError(f"take {self.label}: {which} frame {a + i} has NaN or Inf coordinates")
        ext = np.empty((b - a, 2, 3), np.float32)
        nrm = buf[:b - a] if buf is not None else None
        self.kernels[which].run(views, nrm, ext)
        return ext, nrm

    def blocks(self, which: str, stop: int):
        """Yield (first frame, extent, normals) of ``which``'s next blocks that start before ``stop``."""
        while self.pending and self.pending[0][0] == which and self.pending[0][1] < stop:
            w, a, buf, fut = self.pending.popleft()
            ext, nrm = fut.result()  # re-raises a worker's error
            self._submit()
            yield a, ext, nrm
            if buf is not None:  # authored (copied into USD arrays): reuse the buffer
                self.free[w].append(buf)


def _author_samples(prim, decl, values, t0) -> None:
    """Time samples ``t0 + i`` of every attribute in ``values`` ((n, ...) arrays) on ``prim``."""
    from pxr import Sdf, Usd, Vt

    with Sdf.ChangeBlock():  # no per-sample change notification
        for key, arr in values.items():
            name, type_name = decl[key]
            attr = prim.GetAttribute(name)
            if not attr:  # clip layer: an over with the same attribute name and type
                attr = prim.CreateAttribute(name, type_name, custom=False)
            if isinstance(arr, list):  # USD arrays already (the take's points): shared, not copied
                for i, v in enumerate(arr):
                    attr.Set(v, Usd.TimeCode(t0 + i))
                continue
            conv = Vt.FloatArray.FromNumpy if arr.ndim == 2 else Vt.Vec3fArray.FromNumpy
            for i in range(len(arr)):
                attr.Set(conv(arr[i]), Usd.TimeCode(t0 + i))


def _write_manifest(clip_dir: Path, clip_paths: list[str]) -> None:
    """``manifest.usda``: the attributes the clips provide (declarations only, no values)."""
    from pxr import Sdf, Usd, UsdGeom

    layers = [Sdf.Layer.OpenAsAnonymous(str(clip_dir / Path(p).name)) for p in clip_paths]
    manifest = Usd.ClipsAPI.GenerateClipManifestFromLayers(layers, Sdf.Path(GEOMETRY))
    man_stage = Usd.Stage.Open(manifest)
    UsdGeom.SetStageMetersPerUnit(man_stage, 0.01)
    UsdGeom.SetStageUpAxis(man_stage, UsdGeom.Tokens.y)
    write_layer(manifest, clip_dir / "manifest.usda")


def _author_clip_metadata(layer, clip_paths, chunk, start, F, folder: str) -> None:
    """``clips`` metadata on /Take/Geometry, authored on the layer itself: authoring it through a live
    stage would make USD try (and fail, loudly) to open the clips relative to the anonymous layer."""
    from pxr import Sdf, Vt

    t0, t1 = float(start), float(start + F - 1)
    layer.GetPrimAtPath(GEOMETRY).SetInfo("clips", {"default": {
        "assetPaths": Sdf.AssetPathArray([Sdf.AssetPath(p) for p in clip_paths]),
        "primPath": GEOMETRY,
        "active": Vt.Vec2dArray([(float(start + k * chunk), float(k)) for k in range(len(clip_paths))]),
        "times": Vt.Vec2dArray([(t0, t0), (t1, t1)]),  # clip time = stage time
        "manifestAssetPath": Sdf.AssetPath(f"./{folder}/manifest.usda"),
    }})


def _author_plate(stage, cam, series, files, folder: Path, rel: str, start: int) -> None:
    """Image plane filling ``cam``'s view just behind the farthest exported vertex, textured per frame."""
    from pxr import Kind, Sdf, Usd, UsdGeom, UsdShade, Vt

    folder.mkdir()
    names = []
    for i, src in enumerate(progress(files, desc="plate frames", total=len(files))):
        name = f"{i:06d}{src.suffix.lower()}"
        shutil.copyfile(src, folder / name)
        names.append(f"{rel}/{name}")
    # depth of the plane: beyond every exported vertex of every frame (in the camera's z), plus 2 cm
    zmax = max(float((v @ cam.R[2].astype(np.float32)).max()) + cam.t[2]
               for s in series.values() for v in s.views)
    depth = max(zmax, 1.0) + 2.0
    W, H = cam.width, cam.height
    px = np.array([[-0.5, H - 0.5], [W - 0.5, H - 0.5], [W - 0.5, -0.5], [-0.5, -0.5]])  # BL BR TR TL
    rays = np.c_[px, np.ones(4)] @ np.linalg.inv(cam.K).T
    corners = (depth * rays - cam.t) @ cam.R  # camera -> world: R^T (x - t)
    st = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]], np.float32)
    # BL -> BR -> TR -> TL is counter-clockwise as seen from the camera (image y points down)
    plate = UsdGeom.Xform.Define(stage, PLATE).GetPrim()
    Usd.ModelAPI(plate).SetKind(Kind.Tokens.component)
    plate.CreateAttribute("liplab:camera", Sdf.ValueTypeNames.String).Set(cam.name)
    plate.CreateAttribute("liplab:depthCm", Sdf.ValueTypeNames.Double).Set(depth)
    mesh = UsdGeom.Mesh.Define(stage, f"{PLATE}/Image")
    mesh.CreateSubdivisionSchemeAttr().Set(UsdGeom.Tokens.none)
    mesh.CreateDoubleSidedAttr().Set(True)
    mesh.CreateFaceVertexCountsAttr().Set(Vt.IntArray([4]))
    mesh.CreateFaceVertexIndicesAttr().Set(Vt.IntArray([0, 1, 2, 3]))
    pts = corners.astype(np.float32)
    mesh.CreatePointsAttr().Set(Vt.Vec3fArray.FromNumpy(pts))
    mesh.CreateExtentAttr().Set(Vt.Vec3fArray.FromNumpy(np.stack([pts.min(0), pts.max(0)])))
    UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                            UsdGeom.Tokens.vertex).Set(Vt.Vec2fArray.FromNumpy(st))
    UsdGeom.Scope.Define(stage, f"{PLATE}/Looks")
    mat = UsdShade.Material.Define(stage, f"{PLATE}/Looks/PlateMaterial")
    surf = UsdShade.Shader.Define(stage, f"{PLATE}/Looks/PlateMaterial/Surface")
    surf.CreateIdAttr("UsdPreviewSurface")
    surf.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(1.0)
    surf.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(0.0)
    reader = UsdShade.Shader.Define(stage, f"{PLATE}/Looks/PlateMaterial/StReader")
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
    tex = UsdShade.Shader.Define(stage, f"{PLATE}/Looks/PlateMaterial/Frame")
    tex.CreateIdAttr("UsdUVTexture")
    file_in = tex.CreateInput("file", Sdf.ValueTypeNames.Asset)
    file_in.Set(Sdf.AssetPath(names[0]))  # default: the first frame, for importers that read no samples
    with Sdf.ChangeBlock():
        for i, n in enumerate(names):
            file_in.Set(Sdf.AssetPath(n), Usd.TimeCode(start + i))
    tex.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set("sRGB")
    tex.CreateInput("wrapS", Sdf.ValueTypeNames.Token).Set("clamp")
    tex.CreateInput("wrapT", Sdf.ValueTypeNames.Token).Set("clamp")
    tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(
        reader.ConnectableAPI(), "result")
    rgb = tex.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
    surf.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(rgb)
    mat.CreateSurfaceOutput().ConnectToSource(surf.ConnectableAPI(), "surface")
    binding = UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim())
    binding.Bind(mat)
