"""One way to run a stage: every pipeline stage as one library function of the same shape.

    run_<stage>(dataset, selection=None, *, executor=None, overwrite=False, **options) -> StageReport

* ``dataset`` — the dataset folder (``run_synth``: the folder to create);
* ``selection`` — a :class:`Selection` of subjects and takes (names or shell patterns; None: all);
* ``executor`` — a :class:`liplab.parallel.Executor` (None: in-process); its ``run`` is the only loop
  over tasks, in-process or on a Dask cluster, with the same results;
* ``overwrite`` — replace existing outputs (otherwise an existing output is a one-line error);
* the report — one :class:`TakeRow` per take (what was written, skipped and why, frames, seconds)
  plus stage-level ``info``; :meth:`StageReport.summary` is the line the CLI prints.

The CLI (``liplab <stage>``) builds the Selection and the Executor the same way for every command
(:func:`selection_of`, :func:`executor_of`) and prints the report; the main job
(:mod:`liplab.pipeline`) calls these functions with one shared executor. Adding a stage = one
function here (and its module) + one line in the pipeline (see ARCHITECTURE.md).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["Selection", "TakeRow", "StageReport", "selection_of", "executor_of", "STAGES"]


@dataclass(frozen=True)
class Selection:
    """Subjects and takes to work on: names or shell patterns (None: all)."""

    subjects: tuple[str, ...] | None = None
    takes: tuple[str, ...] | None = None

    @classmethod
    def of(cls, subjects=None, takes=None) -> "Selection":
        """From comma-separated strings or lists (the CLI's ``--subjects`` / ``--takes``)."""
        def norm(v):
            if v is None:
                return None
            items = v.split(",") if isinstance(v, str) else list(v)
            items = tuple(x.strip() for x in items if str(x).strip())
            return items or None
        return cls(norm(subjects), norm(takes))

    @property
    def subjects_csv(self) -> str | None:
        return ",".join(self.subjects) if self.subjects else None

    @property
    def takes_csv(self) -> str | None:
        return ",".join(self.takes) if self.takes else None

    @property
    def subject_list(self) -> list[str] | None:
        return list(self.subjects) if self.subjects else None

    @property
    def take_list(self) -> list[str] | None:
        return list(self.takes) if self.takes else None


@dataclass
class TakeRow:
    """What a stage did to one take (or one subject / one output for stages that work per subject)."""

    subject: str
    take: str
    status: str = "written"          # "written", "skipped" or "failed"
    frames: int = 0
    seconds: float = 0.0
    detail: str = ""


@dataclass
class StageReport:
    stage: str
    rows: list[TakeRow] = field(default_factory=list)
    seconds: float = 0.0
    info: dict = field(default_factory=dict)
    unit: str = "take"          # what a row is: a take, or a subject (synth) or a report (evaluate)

    @property
    def written(self) -> list[TakeRow]:
        return [r for r in self.rows if r.status == "written"]

    @property
    def skipped(self) -> list[TakeRow]:
        return [r for r in self.rows if r.status == "skipped"]

    @property
    def failed(self) -> list[TakeRow]:
        return [r for r in self.rows if r.status == "failed"]

    @property
    def frames(self) -> int:
        return sum(r.frames for r in self.written)

    def summary(self) -> str:
        """One line: what was written, skipped and failed, and how long it took."""
        parts = [f"{len(self.written)} take(s) written ({self.frames} frames)" if self.unit == "take" else
                 f"{len(self.written)} {self.unit}(s) written"]
        if self.skipped:
            why = sorted({r.detail for r in self.skipped if r.detail})
            parts.append(f"{len(self.skipped)} skipped" + (f" ({'; '.join(why)})" if why else ""))
        if self.failed:
            parts.append(f"{len(self.failed)} failed: " + "; ".join(f"{r.subject}/{r.take}: {r.detail}"
                                                                    for r in self.failed))
        return f"{self.stage}: " + ", ".join(parts) + f" in {self.seconds:.1f} s"


def selection_of(args) -> Selection:
    """The Selection of a CLI command's ``--subjects`` / ``--takes`` (when it has them)."""
    return Selection.of(getattr(args, "subjects", None), getattr(args, "takes", None))


def executor_of(args):
    """The Executor of a CLI command's ``--workers`` / ``--scheduler`` (in-process without them)."""
    from liplab.parallel import Executor

    return Executor(getattr(args, "workers", None), getattr(args, "scheduler", None))


def _take_of(line: str) -> tuple[str, str]:
    """(subject, take) named at the start of a failure line "S1/test_01 ...: reason"."""
    head = line.split(":", 1)[0].split()[0] if line.strip() else ""
    sub, _, take = head.partition("/")
    return sub, take


class _Timer:
    def __enter__(self):
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.seconds = time.perf_counter() - self.t0


# ------------------------------------------------------------------------------------- stages
def run_synth(dataset, selection: Selection | None = None, *, executor=None, overwrite: bool = False,
              recipe, profile: str = "default") -> StageReport:
    """§3.1 (generated): the synthetic capture world of a recipe, written to ``dataset``."""
    from liplab.synth.generate import generate

    sel = selection or Selection()
    with _Timer() as t:
        prov = generate(recipe, dataset, profile=profile, overwrite=overwrite, subjects=sel.subject_list,
                        executor=executor)
    rows = [TakeRow(s, "*", "written") for s in prov.get("subjects", {})]
    return StageReport("synth", rows, t.seconds, info={"frames": prov.get("frames", 0), "provenance": prov},
                       unit="subject")


def run_inpaint(dataset, selection: Selection | None = None, *, executor=None, overwrite: bool = False,
                camera: str = "mono", params=None) -> StageReport:
    """§3.2.1: remove the lip tattoo from the tattooed (training) takes' frames."""
    from liplab.inpaint import inpaint_dataset

    sel = selection or Selection()
    with _Timer() as t:
        s = inpaint_dataset(dataset, subjects=sel.subject_list, takes=sel.take_list, overwrite=overwrite,
                            camera=camera, params=params, executor=executor)
    rows = [TakeRow(r[0], r[1], "written", r[2], r[3]) for r in s.takes]
    rows += [TakeRow(sub, tk, "skipped", detail="not tattooed") for sub, tk in s.skipped]
    return StageReport("inpaint", rows, t.seconds, info={"seconds_inpainting": s.seconds})


def run_contours_train(dataset, selection: Selection | None = None, *, executor=None, overwrite: bool = False,
                       out=None, labels_per_condition: int = 8, backend: str = "hgb", camera: str = "mono",
                       max_iter: int | None = None, seed: int = 0) -> StageReport:
    """§3.2.2: train an inner and an outer lip-contour detector per illumination condition."""
    from liplab.contours.run import train_dataset

    sel = selection or Selection()
    out = Path(out) if out is not None else Path(dataset) / "detectors"
    with _Timer() as t:
        s = train_dataset(dataset, out, labels_per_condition=labels_per_condition, backend=backend, camera=camera,
                          subjects=sel.subject_list, overwrite=overwrite, max_iter=max_iter, seed=seed)
    rows = [TakeRow("*", cond, "written", len(e["frames"]), e.get("seconds", 0.0), detail=f"condition {cond}")
            for cond, e in s.conditions.items()]
    return StageReport("contours train", rows, t.seconds, info={"conditions": s.conditions, "out": str(out)})


def run_contours_detect(dataset, selection: Selection | None = None, *, executor=None, overwrite: bool = False,
                        models=None, camera: str = "mono", condition: str | None = None) -> StageReport:
    """§3.2.2: inner/outer lip-contour likelihood maps of every selected take."""
    from liplab.contours.run import detect_dataset

    sel = selection or Selection()
    models = Path(models) if models is not None else Path(dataset) / "detectors"
    with _Timer() as t:
        s = detect_dataset(dataset, models, subjects=sel.subjects_csv, takes=sel.takes_csv, camera=camera,
                           overwrite=overwrite, condition=condition, executor=executor)
    rows = [TakeRow(r[0], r[1], "written", r[3], r[5], detail=f"{r[4]} frame(s) without landmarks" if r[4] else "")
            for r in s.takes]
    return StageReport("contours detect", rows, t.seconds, info={"no_landmarks": sum(r[4] for r in s.takes)})


def run_track(dataset, selection: Selection | None = None, *, executor=None, overwrite: bool = False,
              landmarks="synthetic", camera: str = "mono", model=None, settings=None,
              identity_frames: int = 0) -> StageReport:
    """§3.2: the coarse monocular tracker on every selected take."""
    from liplab.tracking.run import track_dataset

    from liplab.dataset.select import select_takes
    from liplab.tracking.adopt import adopt_identity, adopt_take, is_imported
    from liplab.face_model import FaceModel

    sel = selection or Selection()
    ds, pairs = select_takes(dataset, subjects=sel.subjects_csv, takes=sel.takes_csv)
    # takes whose Coarse mesh another tracker made are adopted (their poses estimated), not re-tracked
    imported = [(sub, t) for sub, t in pairs if is_imported(sub.take(t))]
    rows, lines = [], []
    with _Timer() as t:
        if imported:
            fm = FaceModel.for_dataset(ds.root) if model is None else (model if isinstance(model, FaceModel)
                                                                       else FaceModel.load(model))
            alphas = {}
            for sub, name in imported:
                t0 = time.perf_counter()
                if sub.name not in alphas:
                    alphas[sub.name] = adopt_identity(sub, fm)
                n = adopt_take(sub.take(name), fm, alphas[sub.name], overwrite=True)
                rows.append(TakeRow(sub.name, name, "written", n, time.perf_counter() - t0,
                                    detail="adopted another tracker's mesh (pose estimated)"))
                lines.append(f"{sub.take(name).path}: adopted the imported Coarse mesh ({n} frames; poses estimated)")
        rest = [(sub, name) for sub, name in pairs if (sub, name) not in imported]
        s = None
        if rest or not imported:
            s = track_dataset(ds.root, subjects=sorted({sub.name for sub, _ in rest}) or sel.subject_list,
                              takes=sorted({name for _, name in rest}) or sel.take_list, overwrite=overwrite,
                              landmarks=landmarks, camera=camera, model=model, settings=settings,
                              identity_frames=identity_frames, executor=executor)
            rows += [TakeRow(r.subject, r.take, "written", r.frames,
                             detail=f"{r.untracked} untracked" if r.untracked else "") for r in s.results]
            rows += [TakeRow(*_take_of(f), status="failed", detail=f) for f in s.failed]
            lines += s.lines
    return StageReport("track", rows, t.seconds, info={"lines": lines,
                                                       "untracked": sum(r.untracked for r in s.results) if s else 0})


def run_correspond(dataset, selection: Selection | None = None, *, executor=None, overwrite: bool = False,
                   **registration) -> StageReport:
    """§4.1: the dense tracker↔HQ correspondence of every selected subject (one row per subject)."""
    from liplab.correction import correspond_subject, load_face_model
    from liplab.dataset.select import select_takes

    sel = selection or Selection()
    ds, pairs = select_takes(dataset, subjects=sel.subjects_csv, takes="reference")
    model = load_face_model(ds.root)
    rows, infos = [], {}
    with _Timer() as t:
        for sub, _ in pairs:
            t0 = time.perf_counter()
            infos[sub.name] = correspond_subject(sub, model, overwrite=overwrite, **registration)
            rows.append(TakeRow(sub.name, "reference", "written", 1, time.perf_counter() - t0))
    return StageReport("correspond", rows, t.seconds, info={"subjects": infos, "vertices": model.n_vertices})


def run_baseline(dataset, selection: Selection | None = None, *, executor=None,
                 overwrite: bool = False) -> StageReport:
    """§6: the model-based Contour baseline on the selected (test) takes."""
    from liplab.evaluation.contour_baseline import run_baseline as fit

    sel = selection or Selection.of(takes="test_*")
    with _Timer() as t:
        res = fit(dataset, subjects=sel.subjects_csv, takes=sel.takes_csv or "test_*", overwrite=overwrite)
    rows = [TakeRow(r["subject"], r["take"], "skipped", detail=r["skipped"]) if "skipped" in r else
            TakeRow(r["subject"], r["take"], "written", r.get("frames", 0), detail=str(r.get("path", "")))
            for r in res]
    return StageReport("baseline", rows, t.seconds)


def run_train(dataset, selection: Selection | None = None, *, executor=None, overwrite: bool = False,
              out, regressor: str = "rbf", feature_set: str = "combined", rotation_compensation: bool = False,
              centre: str = "none", shrinkage: float = 1.0, sigma=None, lam=None,
              prototype_stride=None) -> StageReport:
    """§5.2: train a correction model on the selected training takes and save it to ``out``."""
    from liplab.correction import train

    sel = selection or Selection.of(takes="train_*")
    with _Timer() as t:
        cm, info = train(dataset, subjects=sel.subjects_csv, takes=sel.takes_csv or "train_*", regressor=regressor,
                         feature_set=feature_set, rotation_compensation=rotation_compensation, centre=centre,
                         shrinkage=shrinkage, sigma=sigma, lam=lam, prototype_stride=prototype_stride, out=out, overwrite=overwrite, executor=executor)
    rows = [TakeRow(*g.split("/", 1), "written") for g in cm.train_groups_]
    return StageReport("train", rows, t.seconds, info={**info, "out": str(out)})


def run_correct(dataset, selection: Selection | None = None, *, executor=None, overwrite: bool = False,
                model_path, name: str | None = None, smooth="auto", ood_fallback="auto") -> StageReport:
    """§5.2: correct the selected takes with a trained model (``Tracker/Corrected/<name>``)."""
    from liplab.correction import correct

    sel = selection or Selection()
    with _Timer() as t:
        res = correct(dataset, model_path=model_path, subjects=sel.subjects_csv, takes=sel.takes_csv, name=name,
                      overwrite=overwrite, executor=executor, smooth=smooth, ood_fallback=ood_fallback)
    rows = [TakeRow(r["subject"], r["take"], "written", r["frames"],
                    detail=f"{r['corrected']} corrected, mean OOD {r['ood_mean']:.3f}") for r in res]
    return StageReport("correct", rows, t.seconds, info={"results": res})


def run_evaluate(dataset, selection: Selection | None = None, *, executor=None, overwrite: bool = False,
                 protocols=("all",), reports="reports", retrain: bool = False,
                 inputs_key: str | None = None) -> StageReport:
    """§6: evaluation protocols (``evaluation/*.toml``): tables and figures in ``reports``.

    ``inputs_key``: a key of the upstream results the models are trained on (the pipeline passes the
    keys of the stages this one depends on). The model cache is keyed by the dataset's recipe and the
    code only, so when the key differs from the one the cache was built with (a tracker change reran
    tracking, say) every model and feature centre is rebuilt rather than reused."""
    import shutil

    from liplab.dataset import Dataset
    from liplab.evaluation.experiments import Experiment
    from liplab.evaluation.protocols import ProtocolSkipped, protocol_names, run as run_protocol
    from liplab.io_utils import atomic_write_text
    from liplab.log import log

    ds = Dataset.open(dataset)
    names = protocol_names() if list(protocols) == ["all"] else list(protocols)
    rows = []
    stamp = Path(ds.root) / "models" / "inputs_key.txt"
    changed = inputs_key is not None and (stamp.read_text().strip() if stamp.is_file() else None) != inputs_key
    if changed:
        if not retrain and any(stamp.parent.glob("*.npz")):
            log(f"the models in {stamp.parent} may be trained on other upstream results: retraining them")
            retrain = True
        shutil.rmtree(stamp.parent / "feature_centres", ignore_errors=True)
    with _Timer() as t:
        exp = Experiment(ds, force=retrain, executor=executor if executor is not None and executor.distributed
                         else None)
        for n in names:
            t0 = time.perf_counter()
            try:
                path = run_protocol(n, ds, reports=Path(reports), exp=exp)
                rows.append(TakeRow("*", n, "written", 0, time.perf_counter() - t0, detail=str(path)))
            except ProtocolSkipped as why:
                rows.append(TakeRow("*", n, "skipped", 0, time.perf_counter() - t0, detail=f"{n}: skipped ({why})"))
    if inputs_key is not None:       # only after every protocol ran: an interrupted run retrains again
        atomic_write_text(stamp, inputs_key + "\n")
    return StageReport("evaluate", rows, t.seconds, info={"reports": str(reports)}, unit="report")


STAGES = {"synth": run_synth, "inpaint": run_inpaint, "contours train": run_contours_train,
          "contours detect": run_contours_detect, "track": run_track, "correspond": run_correspond,
          "baseline": run_baseline, "train": run_train, "correct": run_correct, "evaluate": run_evaluate}
