"""`liplab bench parallel`: per-take stages on a local Dask cluster, 1 vs 2 workers, side by side.

Data: a copy (in the system temp folder; ``datasets/`` is never written) of a few subjects of the
default-profile dataset (``datasets/default_v2`` when it exists, else ``datasets/default``): the
monocular frames, landmarks, labels and take layers. The contour detectors are trained once on the
copy (``liplab contours train``, not timed).

Measured, per configuration, on a fresh copy (hard links to the read-only frames): the
default-profile **contour detection** (:func:`liplab.contours.run.detect_dataset`, one task per
take) followed by **tracking** (:func:`liplab.tracking.run.track_dataset`: identities, then one
task per take), each writing its outputs atomically into the copy.

* in-process (``workers=None``), default threading;
* a ``LocalCluster`` of 1 worker and of 2 workers, BLAS/OpenMP/Open3D threads set to 1 per worker
  (:data:`liplab.parallel.SINGLE_THREAD_ENV`). The cluster is started before the clock starts
  (its start-up time is reported separately).

The configurations are interleaved (1 worker, 2 workers, in-process, then again) and the best
wall time of each is kept, so that a burst of load from other jobs on a shared machine does not
land on one configuration only; the 1-minute load average is recorded before every run. The
outputs of all runs are compared: contour maps (EXR channels) and tracked meshes must be bitwise
identical.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from liplab.bench import Row, Section

NAME = "parallel"
HELP = "contour detection + tracking on a local Dask cluster: 2 workers vs 1 worker vs in-process"

SUBJECTS = ("S1", "S2", "S5")         # two illumination conditions, 23 takes, 863 frames
QUICK_SUBJECTS = ("S1",)                # detectors need a subject with training takes
TARGET = 1.6


def source_dataset() -> Path:
    """The default-profile dataset to copy from (``datasets/default_v2`` when it exists)."""
    from liplab.errors import InputError

    base = Path(__file__).resolve().parents[2] / "datasets"
    for name in ("default_v2", "default"):
        if (base / name / "dataset.usda").is_file():
            return base / name
    raise InputError(f"no default-profile dataset in {base} (run `liplab synth datasets/default.toml --out "
                     f"datasets/default`)")


def copy_subjects(src: Path, dst: Path, subjects) -> Path:
    """A new dataset at ``dst`` with ``subjects`` of ``src``: dataset layer (subject list narrowed),
    tracker model, and per subject its layers, labels, monocular frames (raw and inpainted) and the
    studio views of the reference capture (no truth, no contour maps)."""
    from pxr import Sdf, Vt

    from liplab.errors import InputError

    dst.mkdir(parents=True)
    shutil.copy2(src / "dataset.usda", dst / "dataset.usda")
    layer = Sdf.Layer.FindOrOpen(str(dst / "dataset.usda"))
    attr = layer.GetAttributeAtPath("/Dataset.liplab:subjects")
    have = list(attr.default)
    missing = [s for s in subjects if s not in have]
    if missing:
        raise InputError(f"{src} has no subject(s) {', '.join(missing)}")
    attr.default = Vt.StringArray(list(subjects))
    layer.Save()
    shutil.copytree(src / "tracker", dst / "tracker")
    for s in subjects:
        (dst / s).mkdir()
        for f in (src / s).iterdir():
            if f.is_file() and f.suffix in (".usda", ".usdc"):
                shutil.copy2(f, dst / s / f.name)
            elif f.is_dir() and f.name not in ("truth", "contours"):
                # frames/, frames_inpainted/ (per camera: the monocular one, and the studio views of the
                # reference capture, which the correspondence stage reads), labels/
                if (f / "mono").is_dir():
                    for cam in f.iterdir():
                        if cam.name == "mono":
                            shutil.copytree(cam, dst / s / f.name / "mono")
                        elif cam.is_dir():
                            (dst / s / f.name / cam.name).mkdir(parents=True)
                            for img in cam.glob("reference_*"):
                                shutil.copy2(img, dst / s / f.name / cam.name / img.name)
                else:
                    shutil.copytree(f, dst / s / f.name)
    return dst


def linked_copy(base: Path, dst: Path) -> Path:
    """A working copy of ``base``: layers copied, everything else hard-linked.

    Safe because every liplab write is atomic (a new file renamed over the old name), so a stage
    never writes into a linked file."""
    def link_or_copy(s, d):
        if Path(s).suffix in (".usda", ".usdc"):
            return shutil.copy2(s, d)
        try:
            os.link(s, d)
        except OSError:
            shutil.copy2(s, d)
        return d

    shutil.copytree(base, dst, copy_function=link_or_copy)
    return dst


def _process_cpu() -> float:
    return time.process_time()


def cpu_seconds(executor) -> list[float]:
    """CPU seconds used so far by this process and (on a cluster) by each worker process."""
    own = [time.process_time()]
    if executor is None:
        return own
    return own + [float(v) for _, v in sorted(executor.client.run(_process_cpu).items())]


def stage_run(root: Path, models: Path, executor) -> dict:
    """Contour detection then tracking of every take of ``root``; wall seconds of each and the CPU
    seconds of the coordinator and of every worker process."""
    from liplab.contours.run import detect_dataset
    from liplab.tracking.run import track_dataset

    c0 = cpu_seconds(executor)
    t0 = time.perf_counter()
    det = detect_dataset(root, models, overwrite=True, executor=executor)
    t1 = time.perf_counter()
    tr = track_dataset(root, overwrite=True, executor=executor)
    t2 = time.perf_counter()
    c1 = cpu_seconds(executor)
    if tr.failed:
        from liplab.errors import LiplabError

        raise LiplabError(f"tracking failed on {root}: {'; '.join(tr.failed)}")
    cpu = [b - a for a, b in zip(c0, c1)]
    return {"contours": t1 - t0, "track": t2 - t1, "total": t2 - t0, "frames": det.frames,
            "takes": len(det.takes), "cpu": sum(cpu), "cpu_workers": cpu[1:]}


_BURN = "import time\nt=time.perf_counter()\nwhile time.perf_counter()-t<{s}:\n    sum(range(10000))\n" \
        "print(time.process_time()/(time.perf_counter()-t))"


def cpu_share_probe(seconds: float = 3.0) -> tuple[float, list[float]]:
    """CPU share (cores) that one, and two, busy processes started from this session obtain right now.

    On a shared machine the kernel's fair scheduler (with autogroup: one share per *session*) decides
    how much of the 2 cores the workers get; this measures it with plain busy loops."""
    import subprocess
    import sys

    def burn(n):
        procs = [subprocess.Popen([sys.executable, "-c", _BURN.format(s=seconds)], stdout=subprocess.PIPE,
                                  text=True) for _ in range(n)]
        return [float(p.communicate()[0].strip() or "nan") for p in procs]

    return burn(1)[0], burn(2)


def fingerprint(root: Path) -> dict:
    """Per take: sha1 of the contour map channels and of the tracked mesh points and weights."""
    import hashlib

    from liplab.dataset import Dataset
    from liplab.dataset.exr import read_exr

    ds = Dataset.open(root)
    out = {}
    for s, t in ds.takes():
        tk = ds.subject(s).take(t)
        h = hashlib.sha1()
        for p in tk.assets("mono", "contours"):
            ch, _ = read_exr(p)
            h.update(np.ascontiguousarray(ch["inner"]).tobytes())
            h.update(np.ascontiguousarray(ch["outer"]).tobytes())
        h.update(np.ascontiguousarray(tk.read_mesh("Coarse")).tobytes())
        h.update(np.ascontiguousarray(tk.read_frame_data("Tracker/Coarse", "weights")).tobytes())
        h.update(np.ascontiguousarray(tk.read_frame_data("Tracker/Coarse", "pose")).tobytes())
        out[f"{s}/{t}"] = h.hexdigest()
    return out


def _load() -> float:
    return os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")


def run(quick: bool) -> Section:
    from liplab.contours.run import train_dataset
    from liplab.parallel import Executor

    subjects = QUICK_SUBJECTS if quick else SUBJECTS
    repeats = 1 if quick else 2
    src = source_dataset()
    section = Section(NAME, "Scale-out on Dask: contour detection + tracking, 2 workers vs 1 (LocalCluster)")
    with tempfile.TemporaryDirectory(prefix="liplab-bench-parallel-") as tmp:
        tmp = Path(tmp)
        base = copy_subjects(src, tmp / "base", subjects)
        t0 = time.perf_counter()
        train_dataset(base, base / "detectors")
        t_train = time.perf_counter() - t0
        models = base / "detectors"
        times: dict[str, list[dict]] = {"1": [], "2": [], "in-process": []}
        loads: dict[str, list[float]] = {k: [] for k in times}
        starts: dict[str, float] = {}
        prints = {}
        executors = {"1": Executor(1), "2": Executor(2)}
        probe_before = cpu_share_probe()
        try:
            for key, ex in executors.items():
                c0 = time.perf_counter()
                ex.__enter__()
                starts[key] = time.perf_counter() - c0
            n = 0
            for _ in range(repeats):
                for key in ("1", "2", "in-process"):
                    n += 1
                    root = linked_copy(base, tmp / f"run{n}")
                    loads[key].append(_load())
                    times[key].append(stage_run(root, models, executors.get(key)))
                    prints.setdefault(key, fingerprint(root))
                    shutil.rmtree(root)
        finally:
            for ex in reversed(list(executors.values())):    # nested start-ups, closed in reverse
                ex.__exit__(None, None, None)
        probe_after = cpu_share_probe()
    best = {k: {m: min(r[m] for r in v) for m in ("contours", "track", "total")} for k, v in times.items()}
    frames, takes = times["1"][0]["frames"], times["1"][0]["takes"]
    identical = prints["1"] == prints["2"] == prints["in-process"]
    identical_12 = prints["1"] == prints["2"]
    speedup = best["1"]["total"] / best["2"]["total"]
    met = speedup >= TARGET if not quick else None
    section.rows += [
        Row(f"contour detection + tracking, {frames} frames / {takes} takes: 2 workers vs 1 worker",
            best["2"]["total"], "s", reference=best["1"]["total"], target=f"≥ {TARGET}× vs 1 worker", passed=met),
        Row("  contour detection only: 2 workers vs 1 worker", best["2"]["contours"], "s",
            reference=best["1"]["contours"]),
        Row("  tracking only (identities, then takes): 2 workers vs 1 worker", best["2"]["track"], "s",
            reference=best["1"]["track"]),
        Row("contour detection + tracking in-process (default threading) vs 1 worker", best["in-process"]["total"],
            "s", reference=best["1"]["total"]),
        Row("contour detection + tracking: 2 workers vs in-process", best["2"]["total"], "s",
            reference=best["in-process"]["total"]),
    ]

    def runs(key):
        return ", ".join(f"{r['total']:.1f} s (load {ld:.1f}; {r['cpu'] / r['total']:.2f} cores used)"
                         for r, ld in zip(times[key], loads[key]))

    def probe(p):
        return f"one busy process {p[0]:.2f} cores, two busy processes {p[1][0]:.2f} + {p[1][1]:.2f} cores"

    two = min(times["2"], key=lambda r: r["total"])
    cpu1 = min(times["1"], key=lambda r: r["total"])["cpu"]

    section.notes += [
        f"data: subjects {', '.join(subjects)} of `{src.name}` (default profile), copied to the temp folder; "
        f"detectors trained once on the copy in {t_train:.0f} s (not timed below)",
        f"best of {repeats} interleaved run(s) each; wall time (1-minute load average before the run): "
        f"1 worker {runs('1')}; 2 workers {runs('2')}; in-process {runs('in-process')}",
        f"speed-up 2 vs 1 worker: {speedup:.2f}× (target ≥ {TARGET}×); the machine is shared: "
        f"{os.cpu_count()} CPUs, load average {min(min(v) for v in loads.values()):.1f}-"
        f"{max(max(v) for v in loads.values()):.1f} during the runs",
        f"cluster start-up (not in the times): 1 worker {starts['1']:.1f} s, 2 workers {starts['2']:.1f} s",
        f"CPU available to this session (busy-loop probe before / after the runs): {probe(probe_before)} / "
        f"{probe(probe_after)}. With the kernel's per-session fair share (autogroup) and other jobs running, the "
        f"workers of one LocalCluster share one session's CPU",
        f"work: 1 worker used {cpu1:.1f} CPU-s in all; the best 2-worker run {two['cpu']:.1f} CPU-s "
        f"(workers {', '.join(f'{c:.1f}' for c in two['cpu_workers'])} CPU-s; {100 * (two['cpu'] / cpu1 - 1):+.0f}% "
        f"vs 1 worker)",
        "outputs (contour map channels, tracked meshes, poses, weights of every take) bitwise identical: "
        + ("yes, in-process = 1 worker = 2 workers" if identical else
           ("1 worker = 2 workers; in-process differs" if identical_12 else "**NO**")),
    ]
    capacity = max(sum(p[1]) / p[0] for p in (probe_before, probe_after) if p[0] > 0)
    if not quick and not met and capacity < TARGET:
        section.notes.append(
            f"the {TARGET}× target cannot be shown under this load: two busy processes of this session obtained at "
            f"most {capacity:.2f}× the CPU of one (a CPU-bound 2-worker run cannot be faster than that); the work "
            f"itself splits evenly over the workers (line above)")
    return section
