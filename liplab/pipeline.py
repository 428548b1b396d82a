"""The main job (`liplab reproduce`, `make reproduce`): dataset → front end → correction → every report.

It is one walk through the stage functions of :mod:`liplab.stages`, with one shared executor (the
Dask cluster of ``--workers N`` stays warm from stage to stage) — no command line is built and no
CLI is called::

    synth → inpaint → contours (train + detect) → track → correspond → baseline → protocols → figures

Each finished stage leaves a marker ``<marker dir>/<stage>.json`` holding its content key: the hash
of the stage's options, of the **source of every liplab module the stage imports** (its import
closure, function-local imports included — so a renderer change reruns inpainting, which imports
the renderer), and of the keys of the stages it depends on. A rerun skips the stages whose key is
unchanged (an interrupted run resumes) and reruns a stage and everything after it when its code, its
options or an upstream result changed.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from liplab.codekeys import code_key, import_closure  # noqa: F401  (import_closure: tests, users)
from liplab.errors import InputError
from liplab.io_utils import atomic_write_text
from liplab.log import log

# ------------------------------------------------------------------------------ stages
@dataclass
class Stage:
    """One step of the main job: ``run()`` calls library stage functions; ``code`` names the modules
    whose import closure is the stage's code; ``deps`` the stages whose results it reads."""

    name: str
    run: Callable[[], object]
    code: tuple[str, ...]
    params: dict = field(default_factory=dict)
    deps: tuple[str, ...] = ()
    what: str = ""


class PeakMemory:
    """Peak resident memory (bytes) of this process and its children (the Dask workers) while the
    ``with`` block runs, sampled every ``interval`` seconds by a background thread."""

    def __init__(self, interval: float = 0.5):
        self.interval = interval
        self.peak = 0

    def _sample(self) -> int:
        import psutil

        me = psutil.Process()
        total = me.memory_info().rss
        for child in me.children(recursive=True):
            try:
                total += child.memory_info().rss
            except psutil.Error:     # a worker that just exited
                pass
        return total

    def __enter__(self):
        import threading

        self._stop = threading.Event()
        self.peak = self._sample()

        def loop():
            while not self._stop.wait(self.interval):
                self.peak = max(self.peak, self._sample())

        self._thread = threading.Thread(target=loop, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self._sample())


class StageRunner:
    def __init__(self, marker_dir: Path):
        self.marker_dir = marker_dir
        self.keys: dict[str, str] = {}
        self.seconds: dict[str, float] = {}
        self.cached: dict[str, bool] = {}
        self.peak_bytes: dict[str, int] = {}
        #: measured parts of the time outside the stages (seconds), for the report's overhead row
        self.overhead: dict[str, float] = {}

    @staticmethod
    def _key(st: Stage, keys: dict[str, str]) -> str:
        h = hashlib.sha256()
        h.update(json.dumps([st.name, st.params, code_key(*st.code), [keys[d] for d in st.deps]],
                            sort_keys=True, default=str).encode())
        return h.hexdigest()[:20]

    def key(self, st: Stage) -> str:
        return self._key(st, self.keys)

    def _marker(self, st: Stage) -> dict:
        marker = self.marker_dir / f"{st.name}.json"
        if not marker.exists():
            return {}
        try:
            return json.loads(marker.read_text())
        except ValueError:
            return {}

    def outdated(self, stages: list[Stage]) -> list[str]:
        """Names of the stages a run would execute (key unlike its marker's), in order; runs nothing.
        A key depends only on code, options and upstream keys, never on results, so the whole plan
        is known before the first stage starts."""
        tk = time.perf_counter()
        keys: dict[str, str] = {}
        out = []
        for st in stages:
            keys[st.name] = self._key(st, keys)
            if self._marker(st).get("key") != keys[st.name]:
                out.append(st.name)
        self.overhead["cache keys"] = self.overhead.get("cache keys", 0.0) + time.perf_counter() - tk
        return out

    def run(self, st: Stage):
        tk = time.perf_counter()
        k = self.key(st)
        done = self._marker(st)
        marker = self.marker_dir / f"{st.name}.json"
        self.overhead["cache keys"] = self.overhead.get("cache keys", 0.0) + time.perf_counter() - tk
        if done:
            if done.get("key") == k:
                self.keys[st.name] = k
                self.seconds[st.name] = float(done.get("seconds", 0.0))
                self.peak_bytes[st.name] = int(done.get("peak_bytes", 0))
                self.cached[st.name] = True
                log(f"stage {st.name}: up to date (cached, key {k})")
                return None
        log(f"stage {st.name}: running ({st.what})")
        t0 = time.perf_counter()
        with PeakMemory() as mem:
            result = st.run()
        dt = time.perf_counter() - t0
        self.marker_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(marker, json.dumps({"key": k, "seconds": round(dt, 1), "peak_bytes": mem.peak,
                                              "finished": time.time()}))
        self.keys[st.name] = k
        self.seconds[st.name] = dt
        self.peak_bytes[st.name] = mem.peak
        self.cached[st.name] = False
        log(f"stage {st.name}: done in {dt:.1f} s" + (f" — {result.summary()}" if hasattr(result, "summary") else ""))
        return result


def recipe_path() -> Path:
    """The default recipe shipped with liplab (package data: works from a non-editable install)."""
    from liplab.resources import recipe

    return recipe("default")


def main_job(dataset: Path, reports: Path, *, profile: str, recipe: Path, executor, generate: bool,
             keys: dict[str, str] | None = None) -> list[Stage]:
    """The stages of the main job, in order. ``keys``: the stage keys of the run (``StageRunner.keys``,
    filled as stages run), read by the protocols stage to tell its model cache what it was trained on."""
    from liplab import stages as S

    keys = {} if keys is None else keys

    def upstream_key(names) -> str:
        return hashlib.sha256(json.dumps([keys.get(n) for n in names]).encode()).hexdigest()[:20]

    out = []
    if generate:
        out.append(Stage("synth", lambda: S.run_synth(dataset, executor=executor, overwrite=True, recipe=recipe,
                                                      profile=profile),
                         ("liplab.synth.generate",), {"profile": profile, "recipe": Path(recipe).read_text()},
                         what="generate the synthetic dataset"))
    base = ("synth",) if generate else ()
    out += [
        Stage("inpaint", lambda: S.run_inpaint(dataset, executor=executor, overwrite=True),
              ("liplab.inpaint.run",), deps=base, what="geometry-guided tattoo inpainting"),
        Stage("contours", lambda: (S.run_contours_train(dataset, overwrite=True),
                                   S.run_contours_detect(dataset, executor=executor, overwrite=True))[1],
              ("liplab.contours.run",), deps=("inpaint",), what="train and run the boosted lip-contour detectors"),
        Stage("track", lambda: S.run_track(dataset, executor=executor, overwrite=True),
              ("liplab.tracking.run", "liplab.tracking.adopt"),
              deps=base, what="coarse monocular tracking"),
        Stage("correspond", lambda: S.run_correspond(dataset, overwrite=True), ("liplab.correction.correspond",),
              deps=("track",), what="dense tracker↔HQ correspondence (§4.1)"),
        Stage("contour_baseline", lambda: S.run_baseline(dataset, overwrite=True),
              ("liplab.evaluation.contour_baseline",), deps=("track", "contours", "correspond"),
              what="model-based Contour baseline"),
        Stage("protocols", lambda: S.run_evaluate(dataset, executor=executor, reports=reports,
                                                  inputs_key=upstream_key(("contours", "correspond", "contour_baseline"))),
              ("liplab.evaluation.protocols", "liplab.evaluation.ladder"), {"reports": str(reports)},
              deps=("contours", "correspond", "contour_baseline"), what="train PS/MS/GR and run every protocol"),
        Stage("figures", lambda: make_figures(dataset, reports), ("liplab.evaluation.figures", "liplab.evaluation.protocols"),
              deps=("protocols",), what="figures"),
    ]
    return out


def make_figures(dataset: Path, reports: Path) -> None:
    import pandas as pd

    from liplab.dataset import Dataset
    from liplab.evaluation import figures
    from liplab.evaluation.experiments import Experiment, ModelSpec, standard_specs, train_subjects
    from liplab.evaluation.tables import method_meshes

    ds = Dataset.open(dataset)
    exp = Experiment(ds)
    figures.contact_sheet(ds, reports / "contact_sheet.png")
    frames = pd.read_csv(reports / "table1_frames.csv")
    specs = standard_specs(ds)
    subj = "S2" if "S2" in ds.subjects() else train_subjects(ds)[0]
    take = sorted(frames.loc[frames["subject"] == subj, "take"].unique())[0]
    figures.error_curves(frames, subj, take, [m for m in ("base", "contour", "ms", "gr") if m in set(frames["method"])],
                         reports / "error_curve.png")
    meshes = method_meshes(exp, subj, take, ["base", "ps", "ms", "gr"], specs, write=False)
    base = frames[(frames["subject"] == subj) & (frames["take"] == take) & (frames["method"] == "base")]
    hard = base[base["category"].isin(["rolling", "pucker", "sticky"])]
    f = int((hard if len(hard) else base).sort_values("error_cm").iloc[-1]["frame"])
    figures.error_heatmaps(exp, subj, take, f, meshes, reports / "error_heatmap.png")
    picks = []
    for cat in ("rolling", "pucker"):
        c = base[base["category"] == cat]
        if len(c):
            picks.append(int(c.sort_values("error_cm").iloc[-1]["frame"]))
    if picks:
        figures.side_views(exp, subj, take, picks, {"base": meshes["base"], "ours (MS)": meshes["ms"]},
                           reports / "side_views.png")
    spec = ModelSpec("ms_rbf_combined", "rbf", "combined", tuple(train_subjects(ds)))
    cv = exp.cv_table(spec)
    if cv is not None:
        figures.cv_surface(cv, reports / "hyperparameters.png")
    if (reports / "temporal.csv").exists():
        figures.smoothing_tradeoff(pd.read_csv(reports / "temporal.csv"), reports / "smoothing.png")
    if (reports / "ood_frames.csv").exists():
        ood = pd.read_csv(reports / "ood.csv")
        fb = ood[(ood["section"] == "fallback") & (ood["cv_chosen"].astype(str).str.contains("yes"))]
        T = pd.to_numeric(fb["threshold"], errors="coerce").dropna()
        figures.ood_scatter(pd.read_csv(reports / "ood_frames.csv"), reports / "ood.png",
                            float(T.iloc[0]) if len(T) else None)
    if (reports / "rotation.csv").exists():
        figures.rotation_curves(pd.read_csv(reports / "rotation.csv"), reports / "rotation.png")


REPORT_FILES = {
    "table1.md": "Table 1: tracking error, Base | Contour | PS | MS | GR, with orderings and bootstrap intervals",
    "table2.md": "Table 2: feature ablation as cross-validation error",
    "table3.md": "Table 3: feature ablation as tracking error",
    "affine_vs_rbf.md": "Affine vs RBF: cross-validation and tracking error",
    "hyperparameters.md": "λ/σ cross-validation grid (figure hyperparameters.png)",
    "outdoor.md": "Outdoor takes and unseen subjects, with ground truth",
    "temporal.md": "Temporal stability: jitter of Base, Ours and the truth; smoothing (`correct --smooth`) chosen on "
                   "training clips, its effect on error and jitter (figure smoothing.png)",
    "ood.md": "The OOD score, measured: Spearman ρ with the gain, AUROC for 'worse than Base', per group and "
              "category; `correct --ood-fallback` at the CV threshold (figure ood.png)",
    "ladder.md": "Diagnosis ladder: oracle targets, oracle features, a constant floor, Ours; the registration error",
    "contour_variants.md": "Contour baseline variants (pose free, generic regularized, inner-lip landmarks) beside Base",
    "learning_curve.md": "Learning curve: MS error vs the number of training frames, every metric (figure "
                         "learning_curve.png)",
    "rotation.md": "Head rotation: Ours with and without rotation compensation vs yaw/pitch angle (figure rotation.png)",
    "front_end.md": "Front end: inpainting PSNR/SSIM, contour F-measures, tracker error",
    "synth.md": "The synthetic world: generation time per stage, the tracker's representational floor",
    "profiles.md": "Every profile's reports (reports/, reports/<profile>/) side by side: Table 1, learning curve, "
                   "wall time, peak memory",
    "performance.md": "Benchmarks (`liplab bench`), each against a reference implementation",
    "contact_sheet.png": "Rendered frames: studio (tattooed, clean), rig views, outdoor",
    "error_heatmap.png": "Per-vertex error heat maps, Base vs Ours (Fig. 15 style)",
    "error_curve.png": "Per-frame error of a test take",
    "side_views.png": "Side views of rolling and protrusion frames (Fig. 11/13 style)",
    "smoothing.png": "Error against jitter of every smoothing candidate per group",
    "ood.png": "OOD score against the correction's gain per frame",
    "learning_curve.png": "MS error against the number of training frames, Base as a band",
    "rotation.png": "Error vs head yaw and pitch, Base | Ours | Ours with rotation compensation",
}


def write_readme(reports: Path, runner: StageRunner, dataset: Path, wall: float, profile: str, *,
                 generated: bool = True) -> Path:
    """reports/README.md and run.json. ``generated``: the run generated ``dataset`` from the profile's
    recipe (else it ran on an existing dataset, whose provenance names the profile, if any)."""
    import os

    from liplab.evaluation.tables import shown

    if generated:
        how = (f"Generated by `liplab reproduce --profile {profile}` "
               f"(`make reproduce{'' if profile == 'default' else ' PROFILE=' + profile}`) on dataset `{shown(dataset)}`.")
    else:
        how = (f"Generated by `liplab reproduce --dataset {shown(dataset)} --reports {shown(reports)}` on that "
               f"existing dataset (profile {profile}, from its provenance).")
    lines = ["# liplab reports", "",
             how + " Every table is rendered from the CSV beside it; every number can be traced to a CSV row.", "",
             "| file | what it shows |", "|---|---|"]
    for f, what in REPORT_FILES.items():
        if (reports / f).exists():
            lines.append(f"| [{f}]({f}) | {what} |")
    lines += ["", "## Machine", "",
              f"{platform.machine()}, {len(os.sched_getaffinity(0))} cores, Python {platform.python_version()}, "
              f"{platform.platform()}", "", "## Wall time and peak memory per stage", "",
              "Peak memory: resident memory of the main process and its Dask workers together, sampled every 0.5 s.",
              "", "| stage | seconds | peak memory (GiB) | |", "|---|---:|---:|---|"]
    for k, v in runner.seconds.items():
        gib = runner.peak_bytes.get(k, 0) / 2 ** 30
        lines.append(f"| {k} | {v:.0f} | {gib:.2f} | {'cached (from an earlier run)' if runner.cached.get(k) else ''} |")
    ran = sum(v for k, v in runner.seconds.items() if not runner.cached.get(k))
    parts = dict(runner.overhead)
    parts["other (stage set-up, dataset opens, this report)"] = max(0.0, wall - ran - sum(parts.values()))
    detail = " · ".join(f"{k} {v:.1f} s" for k, v in parts.items()) if runner.overhead else ""
    lines += [f"| between stages (process start, imports, cluster start, cache keys, dataset opens) | "
              f"{wall - ran:.0f} | |{' ' + detail if detail else ''} |",
              f"| total (this run, from process start) | {wall:.0f} | "
              f"{max(runner.peak_bytes.values(), default=0) / 2 ** 30:.2f} | |", ""]
    by_protocol = protocol_seconds(reports)
    if by_protocol and "protocols" in runner.seconds and not runner.cached.get("protocols"):
        lines += ["## The protocols stage by protocol", "",
                  "Wall time of each protocol in the order they ran (from each report's header). A protocol "
                  "trains the models it needs first, so the first to use a model pays for its training.", "",
                  "| protocol | seconds |", "|---|---:|"]
        lines += [f"| [{n}]({n}.md) | {v:.0f} |" for n, v in by_protocol.items()]
        lines += [f"| sum | {sum(by_protocol.values()):.0f} |", ""]
    run = {"profile": profile, "dataset": shown(dataset), "total_s": round(wall, 1),
           "peak_gib": round(max(runner.peak_bytes.values(), default=0) / 2 ** 30, 2),
           "stages": {k: {"seconds": round(v, 1), "peak_gib": round(runner.peak_bytes.get(k, 0) / 2 ** 30, 2),
                          "cached": bool(runner.cached.get(k))} for k, v in runner.seconds.items()}}
    atomic_write_text(reports / "run.json", json.dumps(run, indent=1) + "\n")
    return atomic_write_text(reports / "README.md", "\n".join(lines))


def protocol_seconds(reports: Path) -> dict[str, float]:
    """{protocol: wall seconds} of the protocol reports in ``reports`` (their headers' "Wall time N s"),
    in the order ``liplab evaluate all`` runs them."""
    import re

    from liplab.evaluation.registry import protocol_names

    out = {}
    for name in protocol_names():
        md = Path(reports) / f"{name}.md"
        m = re.search(r"Wall time (\d+) s\.", md.read_text()) if md.is_file() else None
        if m:
            out[name] = float(m.group(1))
    return out


def _run_info(folder: Path) -> dict | None:
    """The ``run.json`` of a reports folder, or for reports written before run.json existed the same
    facts read back from its README (profile, stage rows, total); None if neither is there."""
    import re

    if (folder / "run.json").is_file():
        try:        # a damaged or foreign run.json is not a run: skipped, never a failure after a long job
            run = json.loads((folder / "run.json").read_text())
            if isinstance(run, dict) and {"profile", "total_s", "peak_gib", "stages"} <= set(run):
                return run
        except ValueError:
            pass
        return None
    readme = folder / "README.md"
    if not readme.is_file():
        return None
    text = readme.read_text()
    m = re.search(r"Generated by `liplab reproduce --profile (\w+)`", text) or \
        re.search(r"existing dataset \(profile (\w+), from its provenance\)", text)
    total = re.search(r"^\| total \(this run, from process start\) \| (\d+) \| ([\d.]+) \|", text, re.M)
    if not m or not total:
        return None
    stages = {k: {"seconds": float(sec), "peak_gib": float(gib), "cached": bool(c.strip())}
              for k, sec, gib, c in re.findall(r"^\| (\w+) \| (\d+) \| ([\d.]+) \|([^|]*)\|$", text, re.M)}
    return {"profile": m.group(1), "total_s": float(total.group(1)), "peak_gib": float(total.group(2)),
            "stages": stages}


def write_profiles(top: Path) -> Path | None:
    """``top/profiles.md``: the profiles whose reports sit in ``top`` (``reports/``) and its subfolders
    (``reports/<profile>/``) side by side — Table 1 in the primary metric, the learning curve, wall
    time and peak memory — from each folder's ``run.json`` (or README). None with fewer than two."""
    import os

    import pandas as pd

    top = Path(top).absolute()
    found = [(d, _run_info(d)) for d in [top] + sorted(x for x in top.iterdir() if x.is_dir())]
    dirs, runs = [d for d, r in found if r is not None], [r for _, r in found if r is not None]
    if len(dirs) < 2:
        return None
    names = [r["profile"] for r in runs]
    rel = [os.path.relpath(d, top) for d in dirs]
    head = "| | " + " | ".join(f"[{n}]({r}/README.md)" for n, r in zip(names, rel)) + " |"
    rows = [head, "|---|" + "---:|" * len(dirs)]
    t1 = [pd.read_csv(d / "table1.csv") if (d / "table1.csv").exists() else None for d in dirs]
    methods = []
    for t in t1:
        if t is not None:
            methods += [m for m in t[t["section"] == "all"]["method"] if m not in methods]

    def cell(t, m, col):
        if t is None:
            return ""
        r = t[(t["section"] == "all") & (t["method"] == m)]
        return "" if r.empty else f"{r[col].iloc[0]:g}"

    rows.append("| test frames (Table 1) | " + " | ".join(cell(t, "base", "frames") for t in t1) + " |")
    for m in methods:
        vals = []
        for t in t1:
            v, b = cell(t, m, "mean_cm"), cell(t, "base", "mean_cm")
            if not v or m == "base":
                vals.append(v)
                continue
            pct = 100 * (1 - float(v) / float(b))
            vals.append(f"{v} ({abs(pct):.1f}% {'below' if pct >= 0 else 'above'} Base)")
        rows.append(f"| Table 1, {m}: mean cm, primary metric | " + " | ".join(vals) + " |")
    lc = [pd.read_csv(d / "learning_curve.csv") if (d / "learning_curve.csv").exists() else None for d in dirs]
    if any(x is not None for x in lc):
        def curve(t):
            if t is None:
                return ""
            a = t[(t["section"] == "all") & (t["method"] != "base")].sort_values("train_frames")
            return " → ".join(f"{int(f)}: {v:g}" for f, v in zip(a["train_frames"], a["mean_cm"]))
        rows.append("| learning curve (MS; training frames: mean cm) | " + " | ".join(curve(t) for t in lc) + " |")
    rows.append("| wall time of the last run (s, from process start) | "
                + " | ".join(f"{r['total_s']:.0f}" for r in runs) + " |")
    rows.append("| of which stages run (not cached) | " + " | ".join(
        f"{sum(v['seconds'] for v in r['stages'].values() if not v['cached']):.0f}" for r in runs) + " |")
    rows.append("| stage time behind these reports (s; cached stages counted with the run that made them) | " + " | ".join(
        f"{sum(v['seconds'] for v in r['stages'].values()):.0f}" for r in runs) + " |")
    rows.append("| peak memory (GiB) | " + " | ".join(f"{r['peak_gib']:.2f}" for r in runs) + " |")
    lines = ["# liplab reports: the profiles side by side", "",
             "Each profile's reports are in their own folder (written by `liplab reproduce`; its README says how); every "
             "figure below is read from that folder's CSV files and `run.json` (its README for runs made before "
             "run.json existed). Errors in cm, primary metric (true "
             "correspondence on synthetic data). Regenerate: `liplab reproduce --profiles-only` (also written at "
             "the end of every `liplab reproduce`).", ""] + rows + [""]
    return atomic_write_text(top / "profiles.md", "\n".join(lines))


def profiles_top(reports: Path) -> Path:
    """The folder holding every profile's reports: ``reports`` itself, or its parent when ``reports``
    is a ``reports/<profile>/`` folder beside the default profile's reports."""
    reports = Path(reports).absolute()
    return reports.parent if _run_info(reports.parent) is not None else reports


def _process_age() -> float:
    """Seconds since this process started (interpreter start-up and imports count as overhead)."""
    import psutil

    return max(0.0, time.time() - psutil.Process().create_time())


def reproduce(*, dataset: Path | None = None, profile: str = "default", reports: Path = Path("reports"),
              workers: int | None = None, scheduler: str | None = None) -> Path:
    """Run every stage (cached ones are skipped) with one executor for all the parallel stages."""
    from liplab.parallel import Executor

    t0 = time.perf_counter() - _process_age()
    generate = dataset is None
    dataset = Path(dataset or Path("datasets") / profile).absolute()
    reports = Path(reports).absolute()
    if not generate and not (dataset / "dataset.usda").exists():
        raise InputError(f"{dataset} is not a liplab dataset")
    reports.mkdir(parents=True, exist_ok=True)
    runner = StageRunner(dataset.parent / f".{dataset.name}.stages" if generate else dataset / ".liplab-stages")
    runner.overhead["process start and imports"] = time.perf_counter() - t0
    executor = Executor(workers, scheduler)
    stages = main_job(dataset, reports, profile=profile, recipe=recipe_path(), executor=executor, generate=generate,
                      keys=runner.keys)
    todo = runner.outdated(stages)
    if not todo:
        log("every stage is up to date: nothing to run (no cluster started)")
    # a local cluster starts in the background (liplab.parallel.Executor): a stage that needs it
    # before it is up waits for it inside its own time
    tc = time.perf_counter()
    with executor if todo else contextlib.nullcontext():
        runner.overhead["cluster start"] = time.perf_counter() - tc
        for st in stages:
            runner.run(st)
        tc = time.perf_counter()
    runner.overhead["cluster shutdown"] = time.perf_counter() - tc
    if not generate:     # the README and run.json name the dataset's own profile, not the option's default
        from liplab.dataset import Dataset

        profile = str((Dataset.open(dataset).provenance or {}).get("profile") or "none")
    readme = write_readme(reports, runner, dataset, time.perf_counter() - t0, profile, generated=generate)
    write_profiles(profiles_top(reports))
    return readme
