"""Scale-out on Dask (issue 9): per-take stages and the λ/σ sweep on a real LocalCluster (loopback).

A two-subject copy (S1 trains, S5 never trained) of the quick dataset is run through the per-take
stages in-process once (the reference); then on a 1-worker and on a 2-worker cluster. Meshes and
maps must be bitwise identical, tables exactly equal. A worker killed while writing a take must
not corrupt the dataset; a task that fails for good is reported with its take and frame range
while the other takes finish.
"""

from __future__ import annotations

import functools
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import liplab.tracking.run as track_mod
from liplab.parallel import Executor, Task, TaskFailures, remove_stale_temporaries

SUBJECTS = ("S1", "S5")
MODEL_NAME = "m"


@pytest.fixture(scope="module", autouse=True)
def _by_value():
    """Task functions defined here are shipped by value (the workers cannot import this test module)."""
    import cloudpickle

    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield
    cloudpickle.unregister_pickle_by_value(sys.modules[__name__])


@pytest.fixture(scope="module")
def base(quick_dataset, tmp_path_factory):
    """Untracked two-subject copy of the quick dataset, with contour detectors trained on S1."""
    from liplab.bench.suite_parallel import copy_subjects
    from liplab.contours.run import train_dataset

    root = copy_subjects(Path(quick_dataset), tmp_path_factory.mktemp("par") / "base", SUBJECTS)
    train_dataset(root, root / "detectors", max_iter=10)
    return root


def fresh(base: Path, dst: Path) -> Path:
    shutil.copytree(base, dst)
    return dst


def run_stages(root: Path, model_path: Path | None, executor) -> None:
    """The per-take stages: contour detection, tracking, correction (each one task per take)."""
    from liplab.contours.run import detect_dataset
    from liplab.correction import correct
    from liplab.tracking.run import track_dataset

    detect_dataset(root, root / "detectors", executor=executor)
    summary = track_dataset(root, executor=executor)
    assert not summary.failed, summary.failed
    if model_path is not None:
        correct(root, model_path=model_path, takes="test_*", name=MODEL_NAME, executor=executor)


def snapshot(root: Path) -> dict:
    """Every per-take output as raw arrays (compared bitwise)."""
    from liplab.dataset import Dataset
    from liplab.dataset.exr import read_exr

    ds = Dataset.open(root)
    out = {}
    for s in ds.subjects():
        sub = ds.subject(s)
        out[f"{s}/identity"] = sub.read_arrays("tracker")["alpha"]
        for t in sub.takes():
            tk = sub.take(t)
            out[f"{s}/{t}/C"] = tk.read_mesh("Coarse")
            for k in ("pose", "weights", "tracked", "residual"):
                out[f"{s}/{t}/{k}"] = tk.read_frame_data("Tracker/Coarse", k)
            maps = [read_exr(p)[0] for p in tk.assets("mono", "contours")]
            out[f"{s}/{t}/maps"] = np.stack([np.stack([m["inner"], m["outer"]]) for m in maps])
            if f"Corrected/{MODEL_NAME}" in tk.meshes():
                out[f"{s}/{t}/corrected"] = tk.read_mesh(f"Corrected/{MODEL_NAME}")
                out[f"{s}/{t}/ood"] = tk.read_frame_data(f"Tracker/Corrected/{MODEL_NAME}", "ood")
    return out


def assert_bitwise(a: dict, b: dict, what: str) -> None:
    assert a.keys() == b.keys(), what
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, (what, k)
        assert a[k].tobytes() == b[k].tobytes(), f"{what}: {k} differs"


@pytest.fixture(scope="module")
def reference(base, tmp_path_factory):
    """In-process run of every stage, plus a correction model trained on S1 (the reference)."""
    from liplab.correction import correspond_subject, load_face_model, train
    from liplab.dataset import Dataset

    root = fresh(base, tmp_path_factory.mktemp("ref") / "ds")
    run_stages(root, None, None)
    ds = Dataset.open(root)
    for s in SUBJECTS:
        correspond_subject(ds.subject(s), load_face_model(root))
    model_path = root / "models" / "corr.npz"
    model_path.parent.mkdir()
    train(root, subjects="S1", takes="train_*", out=model_path)
    from liplab.correction import correct

    correct(root, model_path=model_path, takes="test_*", name=MODEL_NAME)
    return root, model_path, snapshot(root)


@pytest.fixture(scope="module")
def cluster2():
    with Executor(2) as ex:
        yield ex


@pytest.fixture(scope="module")
def cluster1():
    with Executor(1) as ex:
        yield ex


def test_stages_bitwise_identical_with_1_and_2_workers(reference, base, cluster1, cluster2, tmp_path):
    _, model_path, ref = reference
    got = {}
    for n, ex in ((1, cluster1), (2, cluster2)):
        root = fresh(base, tmp_path / f"w{n}")
        run_stages(root, model_path, ex)
        got[n] = snapshot(root)
        assert not list(root.rglob(".*.tmp*")), "temporary files left behind"
    assert_bitwise(got[1], got[2], "1 worker vs 2 workers")
    # every process runs BLAS on one thread (liplab.numerics): the in-process run is identical too,
    # corrected meshes and OOD scores included
    assert_bitwise(ref, got[2], "in-process vs 2 workers")
    tests = {k.rsplit("/", 1)[0] for k in got[2] if "/test_" in k}
    assert len(tests) >= 2 and all(f"{t}/corrected" in got[2] for t in tests)   # S1 and S5 test takes


def test_sweep_exactly_equal_in_process_and_on_cluster(cluster1, cluster2):
    from liplab import regress

    rng = np.random.default_rng(3)
    X = rng.normal(size=(240, 12))
    Y = (np.tanh(X[:, :4]) @ rng.normal(size=(4, 90)) + 0.05 * rng.normal(size=(240, 90))).astype(np.float32)
    groups = np.repeat([f"clip{i}" for i in range(8)], 30)
    for model in ("rbf", "affine"):
        here = regress.cross_validate_groups(X, Y, groups, model=model, n_folds=4)
        for ex in (cluster1, cluster2):
            there = regress.cross_validate_groups(X, Y, groups, model=model, n_folds=4, executor=ex)
            pd.testing.assert_frame_equal(here, there, check_exact=True)


def test_per_take_evaluation_tables_equal(reference, cluster1, cluster2, tmp_path):
    """table1's per-frame errors with one task per take: the per-frame tables are exactly equal with 1 and 2 workers and
    match the in-process protocol; so does the cross-validation table of the model trained with its
    (fold, σ) pairs on the cluster (the 2-worker run then loads that model from the cache)."""
    from liplab.dataset import Dataset
    from liplab.evaluation.experiments import Experiment, standard_specs, test_takes
    from liplab.evaluation.protocols import collect_errors

    root, _, _ = reference
    ds = Dataset.open(root)
    specs = standard_specs(ds)
    pairs = test_takes(ds, SUBJECTS)
    tables = {}
    for key, ex in (("in-process", None), (1, cluster1), (2, cluster2)):
        models = tmp_path / ("models-here" if ex is None else "models-cluster")
        err = collect_errors(Experiment(ds, models_dir=models, executor=ex), pairs, ["base", "ms"], specs,
                             surface=False)          # (the surface metric is slow and adds nothing here)
        tables[key] = (err, pd.read_csv(models / "ms_rbf_combined_cv.csv"))
    for key in (1, 2):
        for a, b in zip(tables["in-process"], tables[key]):
            pd.testing.assert_frame_equal(a, b, check_exact=True)
    assert set(tables[2][0]["subject"]) == {"S1", "S5"} and set(tables[2][0]["method"]) == {"base", "ms"}


# ------------------------------------------------------------------------ failures
def kill_once_at_rename(marker: str, fn, *args):
    """Task wrapper: the first time it runs anywhere, its worker process is killed (SIGKILL) just
    before the take file is renamed into place (the temporary file is complete, the take is not)."""
    import signal

    if not os.path.exists(marker):
        Path(marker).write_text(str(os.getpid()))
        real = os.replace
        root = os.path.dirname(os.path.dirname(marker))

        def dying_replace(src, dst, *a, **kw):
            if str(dst).startswith(root):
                os.kill(os.getpid(), signal.SIGKILL)
            return real(src, dst, *a, **kw)

        os.replace = dying_replace
    return fn(*args)


def test_killed_worker_rerun_elsewhere_dataset_complete(reference, base, cluster2, tmp_path, monkeypatch):
    _, _, ref = reference
    root = fresh(base, tmp_path / "ds")
    marker = root / "S1" / ".killed-marker"
    monkeypatch.setattr(track_mod, "track_take_task",
                        functools.partial(kill_once_at_rename, str(marker), track_mod.track_take_task))
    from liplab.tracking.run import track_dataset

    summary = track_dataset(root, executor=cluster2)
    assert marker.exists() and int(marker.read_text()) not in cluster2.client.run(os.getpid).values()
    assert not summary.failed
    assert len(summary.results) == sum(1 for k in ref if k.endswith("/C"))
    from liplab.dataset import Dataset

    ds = Dataset.open(root)
    for s, t in ds.takes():
        C = ds.subject(s).take(t).read_mesh("Coarse")
        assert C.tobytes() == ref[f"{s}/{t}/C"].tobytes(), f"{s}/{t}"
    assert not list(root.rglob(".*.tmp*")), "the killed writer's temporary file was not removed"


def fail_on(bad: str, fn, root, subject, take, *args):
    if f"{subject}/{take}" == bad:
        raise RuntimeError(f"simulated crash in {subject}/{take}")
    return fn(root, subject, take, *args)


def test_permanent_failure_reported_with_take_and_frames(base, tmp_path, monkeypatch, cli):
    """From the CLI, on its own 2-worker cluster: the dashboard link is printed, the failing take is
    named with its frame range after its retries, every other take is tracked."""
    root = fresh(base, tmp_path / "ds")
    monkeypatch.setattr(track_mod, "track_take_task",
                        functools.partial(fail_on, "S1/test_01", track_mod.track_take_task))
    code, out, err = cli("track", root, "--workers", "2")
    assert code == 2
    assert "dashboard: http://127.0.0.1:" in err
    from liplab.dataset import Dataset

    ds = Dataset.open(root)
    n = ds.subject("S1").take("test_01").num_frames
    assert f"liplab: error: S1/test_01 frames 0-{n - 1}: RuntimeError: simulated crash in S1/test_01" in err
    for s, t in ds.takes():
        assert ("Coarse" in ds.subject(s).take(t).meshes()) == ((s, t) != ("S1", "test_01")), (s, t)
    assert f"tracked {len(ds.takes()) - 1} take(s)" in out


def test_executor_run_collect_orders_failures_and_finishes_others(tmp_path):
    def work(i):
        if i in (1, 3):
            raise ValueError(f"bad {i}")
        (tmp_path / f"{i}.txt").write_text(str(i))
        return i * i

    tasks = [Task(work, (i,), f"T{i} frames {10 * i}-{10 * i + 9}") for i in range(5)]
    with pytest.raises(TaskFailures, match=r"2 of 5 .*T1 frames 10-19: .*bad 1; T3 frames 30-39"):
        Executor(retries=1).run(tasks, desc="demo")
    res, failed = Executor().run_collect(tasks, desc="demo")
    assert res == [0, None, 4, None, 16] and len(failed) == 2
    assert sorted(p.name for p in tmp_path.glob("*.txt")) == ["0.txt", "2.txt", "4.txt"]


def test_executor_nested_and_scatter_in_process():
    ex = Executor()
    with ex, ex:
        assert ex.scatter([1, 2]) == [1, 2] and ex.client is None
    assert Executor(2).distributed and not Executor().distributed


def test_in_process_default_imports_no_dask(base, tmp_path):
    root = fresh(base, tmp_path / "ds")
    code = ("import sys\nfrom liplab.cli import main\n"
            f"assert main(['track', {str(root)!r}, '--subjects', 'S5']) == 0\n"
            "bad = [m for m in ('dask', 'distributed') if m in sys.modules]\n"
            "assert not bad, bad\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env={**os.environ, "LIPLAB_PROGRESS": "0"})
    assert r.returncode == 0, r.stderr


def test_stale_temporaries_and_render_threads(tmp_path, monkeypatch):
    (tmp_path / "S1").mkdir()
    (tmp_path / "S1" / ".test_01.abc123.tmp.usdc").write_bytes(b"half")
    (tmp_path / "S1" / "test_01.usdc").write_bytes(b"good")
    assert remove_stale_temporaries(tmp_path) == 1
    assert [p.name for p in (tmp_path / "S1").iterdir()] == ["test_01.usdc"]
    from liplab.render import raster as render

    monkeypatch.setenv("LIPLAB_NUM_THREADS", "1")
    assert render._nthreads() == 1
    monkeypatch.setenv("LIPLAB_NUM_THREADS", "")
    assert render._nthreads() >= 1


def test_dashboard_is_served(cluster2):
    import urllib.request

    link = cluster2.client.dashboard_link
    assert link.startswith("http://127.0.0.1:")
    with urllib.request.urlopen(link, timeout=30) as r:
        assert r.status == 200


def test_inpaint_on_two_workers_writes_identical_frames(quick_dataset, cluster2, tmp_path):
    """Inpainting (one task per subject) writes the same PNG bytes as the in-process run."""
    from liplab.dataset import Dataset
    from liplab.inpaint import inpaint_dataset

    from liplab.inpaint.evaluate import evaluate

    out, quality = {}, {}
    for key, ex in (("in-process", None), ("2 workers", cluster2)):
        root = tmp_path / key.replace(" ", "_")
        shutil.copytree(quick_dataset, root)
        summary = inpaint_dataset(root, subjects=list(SUBJECTS), overwrite=True, executor=ex)
        quality[key] = evaluate(root, step=2, executor=ex)          # the front-end report's table, per take
        # S5 never trains: none of its takes is tattooed
        assert {s for s, *_ in summary.takes} == {"S1"} and summary.frames > 0
        ds = Dataset.open(root)
        takes = [(s, ds.subject(s).take(t)) for s in SUBJECTS for t in ds.subject(s).takes()]
        out[key] = {f"{s}/{tk.name}/{p.name}": p.read_bytes() for s, tk in takes
                    if "frameInpainted" in tk.asset_kinds("mono") for p in tk.assets("mono", "frameInpainted")}
    assert out["in-process"].keys() == out["2 workers"].keys() and out["in-process"]
    assert all(out["in-process"][k] == out["2 workers"][k] for k in out["in-process"]), "inpainted frames differ"
    pd.testing.assert_frame_equal(quality["in-process"], quality["2 workers"], check_exact=True)
    assert set(quality["2 workers"]["method"]) == {"raw", "telea", "ours"}


def test_usd_and_dask_are_imported_before_the_cluster_start_thread():
    """usd-core's static initializers drop the GIL under the dynamic loader's lock: a thread that
    loads an extension module at that moment deadlocks the process (a `liplab evaluate --workers 2`
    hung so). The executor therefore loads pxr and Dask before its cluster-start thread exists."""
    import subprocess
    import sys

    code = (
        "import sys, threading\n"
        "from liplab.parallel import Executor\n"
        "seen = {}\n"
        "start = threading.Thread.start\n"
        "def spy(self):\n"
        "    seen[self.name] = all(m in sys.modules for m in ('pxr.Usd', 'pxr.UsdGeom', 'pxr.Sdf', 'distributed'))\n"
        "    start(self)\n"
        "threading.Thread.start = spy\n"
        "Executor._connect = lambda self: None\n"
        "ex = Executor(workers=1)\n"
        "assert 'pxr.Usd' not in sys.modules\n"
        "ex.__enter__()\n"
        "ex._ready()\n"
        "print(seen.get('liplab-cluster-start'))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "True"
