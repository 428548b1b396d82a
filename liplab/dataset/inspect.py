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


def describe_take(take, entry=None) -> dict:
    """Frame count, fps, meshes (topology), cameras (size, focal, assets), per-frame data, stages present;
    with ``entry`` (the take's :class:`~liplab.dataset.manifest.TakeEntry`) its role and condition."""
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
    out = {"path": str(take.path)}
    if entry is not None:
        out.update(role=entry.role, condition=entry.condition)
    out.update({"frames": take.num_frames, "fps": take.fps, "start": take.start, "end": take.end, "meshes": meshes,
                "cameras": cameras, "frame_data": frame_data, "stages": stages})
    try:
        out["tattooed"] = bool(take.read_attribute("", "tattooed"))
    except InputError:
        out["tattooed"] = False
    if take.subject is not None:
        out["labels"] = (take.subject.dir / "labels" / f"{take.name}.json").is_file()
    if cats is not None:
        out["categories"] = {c: cats.count(c) for c in sorted(set(cats))}
    return out


def _mp(which):
    from liplab.dataset.take import mesh_path

    return mesh_path(which)


def describe_subject(subj, manifest=None) -> dict:
    manifest = manifest if manifest is not None else subj.dataset.manifest()
    entry = manifest.subjects.get(subj.name)
    out = {"name": subj.name, "train": bool(entry.train) if entry else None, "reference": None,
           "array_groups": subj.array_groups(), "takes": {}}
    if subj.has_reference():
        ref = subj.read_reference()
        out["reference"] = {"vertices": int(len(ref["points"])), "triangles": int(len(ref["faces"])),
                            "landmarks": None if ref["landmarks"] is None else int(len(ref["landmarks"])),
                            "mouth_mask": ref["mouth_mask"] is not None}
    for name in subj.takes():
        entry = manifest.takes.get((subj.name, name))
        try:
            out["takes"][name] = describe_take(subj.take(name), entry)
        except InputError as err:
            out["takes"][name] = {"error": str(err), **({"role": entry.role} if entry else {})}
    return out


def describe(path: str | Path, *, camera: str = "mono") -> dict:
    """Description of a dataset folder, a subject folder or a take, named as
    :func:`liplab.dataset.select.resolve_target` accepts (``DATASET[/SUBJECT[/TAKE[.usdc]]]``).

    A dataset's description also has its ``manifest`` (stored or derived) and the ``pipeline``: what
    each stage still needs and the command that supplies it (:mod:`liplab.dataset.readiness`)."""
    from liplab.dataset import Dataset, Take
    from liplab.dataset import manifest as mf
    from liplab.dataset.readiness import pipeline
    from liplab.dataset.select import resolve_target

    kind, path = resolve_target(path)
    if kind == "usd":
        raise InputError(f"{path} is not a dataset folder, a subject folder or a take file (.usdc)")
    if kind == "take":
        take = Take.open(path)
        entry = None
        if take.subject is not None:
            entry = take.subject.dataset.manifest().takes.get((take.subject.name, take.name))
        return {"take": describe_take(take, entry)}
    if kind == "subject":
        if not (path.parent / "dataset.usda").is_file():
            raise InputError(f"{path} is a subject folder outside a dataset (no {path.parent / 'dataset.usda'})")
        ds = Dataset.open(path.parent)
        return {"dataset": str(ds.root), "subjects": {path.name: describe_subject(ds.subject(path.name))}}
    ds = Dataset.open(path)
    manifest = ds.manifest()
    out = {"dataset": str(ds.root), "provenance": ds.provenance,
           "recipe": (ds.recipe_text or "").strip().splitlines()[0] if ds.recipe_text else None,
           "manifest": {"stored": mf.read_stored(ds) is not None,
                        "trainable": manifest.trainable_subjects(), "held_out": manifest.held_out_subjects(),
                        "roles": {r: len(manifest.takes_with(r)) for r in mf.ROLES},
                        "conditions": manifest.conditions()},
           "subjects": {s: describe_subject(ds.subject(s), manifest) for s in ds.subjects()}}
    out["pipeline"] = [st.as_dict() for st in pipeline(out, ds.root, camera)]
    return out


def format_take(name: str, d: dict, indent: str = "  ") -> list[str]:
    if "error" in d:
        return [f"{indent}take {name}{' [' + d['role'] + ']' if d.get('role') else ''}: ERROR {d['error']}"]
    role = ""
    if d.get("role"):
        role = f" [{d['role']}" + (f", {d['condition']}" if d.get("condition") else "") + "]"
    lines = [f"{indent}take {name}{role}: {d['frames']} frames at {d['fps']:g} fps "
             f"(time codes {d['start']}..{d['end']})"]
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
    m = d.get("manifest")
    if m:
        roles = ", ".join(f"{n} {r}" for r, n in m["roles"].items() if n)
        src = "stored in dataset.usda" if m["stored"] else \
            "derived from take attributes and names (liplab convert manifest stores one)"
        lines.append(f"  manifest ({src}): trainable {', '.join(m['trainable']) or 'none'}; held out "
                     f"{', '.join(m['held_out']) or 'none'}; takes: {roles or 'none'}"
                     + (f"; conditions {', '.join(m['conditions'])}" if m["conditions"] else ""))
    for name, s in d["subjects"].items():
        ref = s["reference"]
        ref_s = (f"reference {ref['vertices']} vertices, {ref['triangles']} triangles"
                 + (f", {ref['landmarks']} landmarks" if ref["landmarks"] else "")
                 + (", mouth mask" if ref["mouth_mask"] else "")) if ref else "no reference capture"
        groups = f"; arrays: {', '.join(s['array_groups'])}" if s["array_groups"] else ""
        train = {True: " (trainable)", False: " (held out)"}.get(s.get("train"), "")
        lines.append(f"subject {name}{train}: {len(s['takes'])} take(s); {ref_s}{groups}")
        for tname, t in s["takes"].items():
            lines += format_take(tname, t)
    if d.get("pipeline"):
        from liplab.dataset.readiness import Stage, format_stages

        stages = [Stage(p["stage"], p["needs"], p["command"], p["missing"], p["of"], p.get("note", ""))
                  for p in d["pipeline"]]
        lines += format_stages(stages)
    return "\n".join(lines) + "\n"
