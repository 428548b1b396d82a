"""`liplab info`: what a dataset, subject or take contains (plain data, then text)."""

from __future__ import annotations

from pathlib import Path

from liplab.errors import InputError

# Pipeline stages and how to tell they have run on a take.
STAGES = [
    ("capture", "GroundTruth mesh"),
    ("frames", "camera frames"),
    ("inpaint", "inpainted frames"),
    ("contours", "contour maps"),
    ("track", "Coarse tracker mesh"),
    ("correct", "Corrected/<model> meshes"),
]


def describe_take(take) -> dict:
    """Frame count, fps, meshes (topology), cameras (size, focal, assets), per-frame data, stages present."""
    meshes = {}
    for which in take.meshes():
        faces = take.read_faces(which)
        first = take.read_mesh(which, 0, 1)
        meshes[which] = {"vertices": int(first.shape[1]), "triangles": int(len(faces)),
                         "frames": int(take._layer.GetNumTimeSamplesForPath(_mp(which).AppendProperty("points")))}
    cameras = {}
    for cam in take.cameras():
        info = {"calibrated": take.has_calibration(cam), "assets": {}}
        if info["calibrated"]:
            try:
                c = take.read_camera(cam)
                info.update(width=c.width, height=c.height, fx=float(c.K[0, 0]), fy=float(c.K[1, 1]),
                            center_cm=[round(float(v), 3) for v in c.center])
            except InputError as err:
                info["error"] = str(err)
        for kind in take.asset_kinds(cam):
            info["assets"][kind] = len(take.asset_strings(cam, kind))
        data = take.frame_data(f"Capture/Cameras/{cam}")
        if data:
            info["frame_data"] = data
        cameras[cam] = info
    frame_data = {}
    for which in dict.fromkeys(take.meshes() + ["Coarse"]):
        names = take.frame_data(str(_mp(which))[len("/Take/"):])
        if names:
            frame_data[which] = names
    kinds = {k for c in cameras.values() for k in c["assets"]}
    stages = {
        "capture": "GroundTruth" in meshes,
        "frames": "frame" in kinds,
        "inpaint": "frameInpainted" in kinds,
        "contours": "contours" in kinds,
        "track": "Coarse" in meshes,
        "correct": any(w.startswith("Corrected/") for w in meshes),
    }
    cats = take.categories()
    out = {"path": str(take.path), "frames": take.num_frames, "fps": take.fps, "start": take.start,
           "end": take.end, "meshes": meshes, "cameras": cameras, "frame_data": frame_data, "stages": stages}
    if cats is not None:
        out["categories"] = {c: cats.count(c) for c in sorted(set(cats))}
    return out


def _mp(which):
    from liplab.dataset.take import mesh_path

    return mesh_path(which)


def describe_subject(subj) -> dict:
    out = {"name": subj.name, "reference": None, "array_groups": subj.array_groups(), "takes": {}}
    if subj.has_reference():
        ref = subj.read_reference()
        out["reference"] = {"vertices": int(len(ref["points"])), "triangles": int(len(ref["faces"])),
                            "landmarks": None if ref["landmarks"] is None else int(len(ref["landmarks"])),
                            "mouth_mask": ref["mouth_mask"] is not None}
    for name in subj.takes():
        try:
            out["takes"][name] = describe_take(subj.take(name))
        except InputError as err:
            out["takes"][name] = {"error": str(err)}
    return out


def describe(path: str | Path) -> dict:
    """Description of a dataset folder, a subject folder or a take file."""
    from liplab.dataset import Dataset, Take

    path = Path(path)
    if not path.exists():
        raise InputError(f"not found: {path}")
    if path.is_file() and path.suffix == ".usdc":
        return {"take": describe_take(Take.open(path))}
    if path.is_file() and path.name == "subject.usda":
        path = path.parent
    elif path.is_file() and path.name != "dataset.usda":
        raise InputError(f"{path} is not a dataset folder, a subject folder or a take file (.usdc)")
    if path.is_dir() and (path / "subject.usda").is_file() and (path.parent / "dataset.usda").is_file():
        ds = Dataset.open(path.parent)
        return {"dataset": str(ds.root), "subjects": {path.name: describe_subject(ds.subject(path.name))}}
    ds = Dataset.open(path)
    return {"dataset": str(ds.root), "provenance": ds.provenance,
            "recipe": (ds.recipe_text or "").strip().splitlines()[0] if ds.recipe_text else None,
            "subjects": {s: describe_subject(ds.subject(s)) for s in ds.subjects()}}


def format_take(name: str, d: dict, indent: str = "  ") -> list[str]:
    if "error" in d:
        return [f"{indent}take {name}: ERROR {d['error']}"]
    lines = [f"{indent}take {name}: {d['frames']} frames at {d['fps']:g} fps (time codes {d['start']}..{d['end']})"]
    for which, m in d["meshes"].items():
        extra = f"  [{', '.join(d['frame_data'][which])}]" if which in d["frame_data"] else ""
        lines.append(f"{indent}  mesh {which}: {m['vertices']} vertices, {m['triangles']} triangles, "
                     f"{m['frames']} frames{extra}")
    if "Coarse" in d["frame_data"] and "Coarse" not in d["meshes"]:
        lines.append(f"{indent}  tracker data: {', '.join(d['frame_data']['Coarse'])}")
    for cam, c in d["cameras"].items():
        if c.get("error"):
            desc = f"ERROR {c['error']}"
        elif c["calibrated"]:
            desc = f"{c['width']}x{c['height']}, fx {c['fx']:.1f} px, centre {c['center_cm']} cm"
        else:
            desc = "not calibrated"
        assets = ", ".join(f"{k} x{v}" for k, v in c["assets"].items()) or "no assets"
        fd = f"; data: {', '.join(c['frame_data'])}" if c.get("frame_data") else ""
        lines.append(f"{indent}  camera {cam}: {desc}; {assets}{fd}")
    present = [s for s, on in d["stages"].items() if on]
    missing = [s for s, on in d["stages"].items() if not on]
    lines.append(f"{indent}  stages present: {', '.join(present) or 'none'}"
                 + (f" (missing: {', '.join(missing)})" if missing else ""))
    if d.get("categories"):
        lines.append(f"{indent}  categories: " + ", ".join(f"{k} {v}" for k, v in d["categories"].items()))
    return lines


def format_description(d: dict) -> str:
    lines = []
    if "take" in d:
        t = d["take"]
        lines.append(t["path"])
        lines += format_take(Path(t["path"]).stem, t, indent="")
        return "\n".join(lines) + "\n"
    lines.append(f"dataset {d['dataset']}: {len(d['subjects'])} subject(s)")
    if d.get("recipe"):
        lines.append(f"  recipe: {d['recipe']}")
    for name, s in d["subjects"].items():
        ref = s["reference"]
        ref_s = (f"reference {ref['vertices']} vertices, {ref['triangles']} triangles"
                 + (f", {ref['landmarks']} landmarks" if ref["landmarks"] else "")
                 + (", mouth mask" if ref["mouth_mask"] else "")) if ref else "no reference capture"
        groups = f"; arrays: {', '.join(s['array_groups'])}" if s["array_groups"] else ""
        lines.append(f"subject {name}: {len(s['takes'])} take(s); {ref_s}{groups}")
        for tname, t in s["takes"].items():
            lines += format_take(tname, t)
    return "\n".join(lines) + "\n"
