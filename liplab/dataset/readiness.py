"""What each pipeline stage still needs, and which command supplies it (shown by ``liplab info``).

Computed from :func:`liplab.dataset.inspect.describe` (which reads every take once) plus a few files
of the dataset folder. Which takes a stage needs follows their manifest role
(:mod:`liplab.dataset.manifest`): truth meshes and contour labels only for the takes the method learns
from (train; labels also calibration), corrections for the takes it is evaluated on (test, outdoor),
frames, landmarks and tracking for every take.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

LIST_AT_MOST = 4


@dataclass
class Stage:
    name: str
    needs: str                       # what the stage needs, in words
    command: str                     # the command that supplies it
    missing: list[str] = field(default_factory=list)   # subjects / takes lacking it
    of: int = 0                      # how many subjects / takes need it
    note: str = ""

    @property
    def ok(self) -> bool:
        return not self.missing

    def as_dict(self) -> dict:
        return {"stage": self.name, "ok": self.ok, "needs": self.needs, "missing": self.missing, "of": self.of,
                "command": fill(self.command, self.missing[0]) if self.missing else self.command,
                **({"note": self.note} if self.note else {})}


def _takes(d: dict, roles: tuple[str, ...] | None = None):
    for s, sd in d["subjects"].items():
        for t, td in sd["takes"].items():
            if "error" in td:
                continue
            if roles is None or td.get("role") in roles:
                yield s, t, td


def pipeline(d: dict, root: Path, camera: str = "mono") -> list[Stage]:
    """The stages of a dataset description ``d`` (:func:`describe`) in pipeline order."""
    D = str(root)
    stages: list[Stage] = []

    def stage(name, needs, command, items, have, note=""):
        items = list(items)
        st = Stage(name, needs, command, [label for label, ok in ((i[0], have(i)) for i in items) if not ok],
                   len(items), note)
        stages.append(st)
        return st

    subjects = list(d["subjects"].items())
    take_items = [(f"{s}/{t}", td) for s, t, td in _takes(d)]

    def cam(td):
        return td["cameras"].get(camera, {})

    stage("tracker model", f"{D}/tracker/model.npz (the tracker's linear face model)",
          f"liplab convert tracker-model neutral.obj --blendshapes shapes/ --landmarks landmarks.txt --dataset {D}",
          [("dataset", None)], lambda i: (Path(root) / "tracker" / "model.npz").is_file())
    stage("reference capture", "the neutral HQ mesh with 68 3D landmarks (subject.usda /Subject/Reference)",
          f"liplab convert reference neutral.obj --landmarks landmarks.txt --dataset {D} --subject {{S}}",
          [(s, sd) for s, sd in subjects], lambda i: _reference_ok(i[1]))
    stage("reference take", "a take with role reference (the reference capture filmed by the tracking camera)",
          f"liplab convert images ref.mp4 --dataset {D} --subject {{S}} --take reference --camera {camera} --role reference",
          [(s, sd) for s, sd in subjects], lambda i: any(td.get("role") == "reference" for td in i[1]["takes"].values()))
    stage("frames", f"frames of camera {camera}",
          f"liplab convert images video.mp4 --dataset {D} --subject {{S}} --take {{T}} --camera {camera}",
          take_items, lambda i: "frame" in cam(i[1]).get("assets", {}))
    stage("calibration", f"calibrated camera {camera} (intrinsics, image size)",
          f"liplab convert cameras calib.yaml --dataset {D} --subject {{S}} --take {{T}} --add",
          take_items, lambda i: bool(cam(i[1]).get("calibrated")))
    stage("landmarks", f"68 2D landmarks per frame of camera {camera}",
          f"liplab convert landmarks openface.csv --dataset {D} --subject {{S}} --take {{T}} --camera {camera} "
          f"(or liplab track --landmarks dlib)",
          take_items, lambda i: "landmarks" in cam(i[1]).get("frame_data", []))
    stage("truth meshes", "GroundTruth meshes of the train takes (the multi-view capture)",
          f"liplab convert meshes scans/ --dataset {D} --subject {{S}} --take {{T}} --as GroundTruth --add",
          [(f"{s}/{t}", td) for s, t, td in _takes(d, ("train",))], lambda i: "GroundTruth" in i[1]["meshes"])
    labelled = {}
    for s, t, td in _takes(d, ("train", "calibration")):
        labelled.setdefault(td.get("condition") or "default", []).append(bool(td.get("labels")))
    stage("contour labels", "labelled frames (labels/<take>.json) of a train or calibration take per condition",
          f"liplab convert labels contours.json --dataset {D} --subject {{S}} --take {{T}}",
          [(f"condition {c}", v) for c, v in sorted(labelled.items())], lambda i: any(i[1]))
    stage("inpaint", "inpainted frames of the tattooed takes", f"liplab inpaint {D}",
          [(f"{s}/{t}", td) for s, t, td in _takes(d) if td.get("tattooed")],
          lambda i: "frameInpainted" in cam(i[1]).get("assets", {}))
    det = Path(root) / "detectors" / "detectors.json"
    stage("contour detectors", f"trained lip contour detectors ({D}/detectors, where liplab reproduce puts them)",
          f"liplab contours train {D} --out {D}/detectors", [("dataset", None)], lambda i: det.is_file(),
          note="" if det.is_file() else "looked for detectors/detectors.json in the dataset folder")
    stage("contours", f"inner/outer lip contour maps of camera {camera} (every take but the reference)",
          f"liplab contours detect {D} --models {D}/detectors",
          [(f"{s}/{t}", td) for s, t, td in _takes(d, ("train", "test", "outdoor", "calibration"))],
          lambda i: "contours" in cam(i[1]).get("assets", {}))
    stage("track", "Coarse tracker meshes", f"liplab track {D}", take_items, lambda i: "Coarse" in i[1]["meshes"])
    stage("correspond", "the tracker<->HQ correspondence (array group 'correspondence')", f"liplab correspond {D}",
          [(s, sd) for s, sd in subjects], lambda i: "correspondence" in i[1]["array_groups"])
    stage("correct", "Corrected/<model> meshes of the test and outdoor takes",
          f"liplab train {D} --out model.npz; liplab correct {D} --model model.npz",
          [(f"{s}/{t}", td) for s, t, td in _takes(d, ("test", "outdoor"))],
          lambda i: any(w.startswith("Corrected/") for w in i[1]["meshes"]))
    return stages


def _reference_ok(sd: dict) -> bool:
    ref = sd.get("reference")
    if not ref:
        return False
    if ref.get("landmarks"):
        return True
    # no stored 3D landmarks: the correspondence triangulates them from >= 2 calibrated views of the
    # reference take with 2D landmarks (the synthetic studio does this)
    for td in sd["takes"].values():
        if td.get("role") == "reference" and "error" not in td:
            views = [c for c in td["cameras"].values() if c.get("calibrated") and "landmarks" in c.get("frame_data", [])]
            return len(views) >= 2
    return False


def fill(command: str, item: str) -> str:
    """``command`` with ``{S}`` / ``{T}`` replaced by the subject and take of the first missing item."""
    subject, _, take = item.partition("/")
    if item == "dataset" or item.startswith("condition "):
        subject, take = "S", "T"
    return command.replace("{S}", subject).replace("{T}", take or "T")


def format_stages(stages: list[Stage]) -> list[str]:
    width = max(len(s.name) for s in stages)
    lines = ["pipeline (what each stage needs; `liplab info --json` lists everything):"]
    for s in stages:
        if s.of == 0:
            lines.append(f"  {s.name:<{width}}  -    nothing needs it")
        elif s.ok:
            lines.append(f"  {s.name:<{width}}  ok   ({s.of})" if s.of > 1 else f"  {s.name:<{width}}  ok")
        else:
            shown = ", ".join(s.missing[:LIST_AT_MOST]) + (f" and {len(s.missing) - LIST_AT_MOST} more"
                                                          if len(s.missing) > LIST_AT_MOST else "")
            who = "" if s.missing == ["dataset"] else f" for {len(s.missing)} of {s.of}: {shown}"
            lines.append(f"  {s.name:<{width}}  MISSING {s.needs}{who}")
            lines.append(f"  {'':<{width}}    -> {fill(s.command, s.missing[0])}")
    return lines
