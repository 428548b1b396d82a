"""The main job (liplab.pipeline): stage cache keys from import closures, reruns, the whole job."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from liplab import pipeline
from liplab.pipeline import Stage, StageRunner, import_closure

ROOT = Path(__file__).resolve().parents[1]


def test_import_closure_follows_function_local_imports():
    # inpainting renders the reference texture through the renderer the synthetic world uses too
    # (liplab.render): a renderer change must rerun it (the hand-written code keys of the old main job missed this)
    inpaint = import_closure("liplab.inpaint.run")
    assert "liplab.render.raster" in inpaint and "liplab.dataset" in inpaint
    track = import_closure("liplab.tracking.run")
    assert "liplab.tracking.fit" in track and not any(m.startswith("liplab.inpaint") for m in track)
    assert "liplab.inpaint.run" not in import_closure("liplab.correction.correspond")


def test_cache_reruns_exactly_the_stages_a_change_affects(tmp_path, monkeypatch):
    sources = {"m.a": "1", "m.b": "1", "m.c": "1"}
    monkeypatch.setattr(pipeline, "code_key", lambda *mods: "|".join(sources[m] for m in mods))
    calls = []

    def stages(opt="x"):
        return [Stage("a", lambda: calls.append("a"), ("m.a",), {"opt": opt}),
                Stage("b", lambda: calls.append("b"), ("m.b",), deps=("a",)),
                Stage("c", lambda: calls.append("c"), ("m.c",))]

    def run(**kw):
        runner = StageRunner(tmp_path / "markers")
        plan = runner.outdated(stages(**kw))         # the plan, known before anything runs ...
        n = len(calls)
        for st in stages(**kw):
            runner.run(st)
        assert calls[n:] == plan                      # ... is exactly what runs
        return runner

    run()
    assert calls == ["a", "b", "c"]
    calls.clear()
    r = run()                                   # nothing changed: nothing reruns
    assert calls == [] and all(r.cached.values())
    sources["m.a"] = "2"                        # a's code changed: a and what depends on it
    run()
    assert calls == ["a", "b"]
    calls.clear()
    run(opt="y")                                # an option of a changed: the same
    assert calls == ["a", "b"]
    calls.clear()
    sources["m.c"] = "2"
    run(opt="y")
    assert calls == ["c"]


def test_main_job_stages_call_the_library_not_the_cli():
    # the main job is one walk through liplab.stages: no stage imports the CLI
    for st in pipeline.main_job(Path("/nonexistent"), Path("/nonexistent"), profile="quick",
                                recipe=pipeline.recipe_path(), executor=None, generate=True):
        assert not any(m.startswith("liplab.cli") for mod in st.code for m in import_closure(mod)), st.name
    assert not any(m.startswith("liplab.cli") for m in import_closure("liplab.pipeline"))


@pytest.mark.slow
def test_reproduce_quick_end_to_end_and_resume(tmp_path):
    """`liplab reproduce --profile quick` writes every report; a second run reruns nothing."""
    env = {**os.environ, "LIPLAB_PROGRESS": "0"}
    cmd = [sys.executable, "-m", "liplab", "reproduce", "--profile", "quick", "--reports", str(tmp_path / "rep")]
    subprocess.run(cmd, cwd=tmp_path, env=env, check=True, capture_output=True, text=True, timeout=1800)
    for f in ("table1.md", "ladder.md", "outdoor.md", "front_end.md", "README.md"):
        assert (tmp_path / "rep" / f).is_file(), f
    again = subprocess.run(cmd, cwd=tmp_path, env=env, check=True, capture_output=True, text=True, timeout=600)
    assert again.stderr.count("up to date (cached") >= 8 and "running" not in again.stderr
    assert "no cluster started" in again.stderr and "Dask cluster" not in again.stderr


@pytest.mark.slow
def test_non_editable_install_runs_the_quick_job(tmp_path):
    """`pip install .` (not editable) in a fresh venv finds the recipe and the protocols (package data)."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    pip = venv / "bin" / "pip"
    subprocess.run([str(pip), "install", "-q", str(ROOT)], check=True, timeout=1800)
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {**os.environ, "LIPLAB_PROGRESS": "0"}
    subprocess.run([str(venv / "bin" / "liplab"), "reproduce", "--profile", "quick"], cwd=work, env=env, check=True,
                   capture_output=True, text=True, timeout=1800)
    assert (work / "reports" / "quick" / "table1.md").is_file()


def test_readme_reports_the_time_between_stages(tmp_path):
    """The overhead row is the wall time minus the stages that ran in this run (cached ones excluded)."""
    runner = pipeline.StageRunner(tmp_path / "markers")
    runner.seconds.update({"synth": 100.0, "inpaint": 10.0})
    runner.cached.update({"synth": True, "inpaint": False})
    runner.peak_bytes.update({"synth": 2 ** 30, "inpaint": 2 ** 30})
    text = pipeline.write_readme(tmp_path, runner, tmp_path / "ds", 14.4, "quick").read_text()
    assert "| between stages (process start, imports, cluster start, cache keys, dataset opens) | 4 | | |" in text
    runner.overhead.update({"process start and imports": 1.5, "cluster start": 2.0})
    text = pipeline.write_readme(tmp_path, runner, tmp_path / "ds", 14.4, "quick").read_text()
    assert ("| 4 | | process start and imports 1.5 s · cluster start 2.0 s · other (stage set-up, dataset opens, "
            "this report) 0.9 s |") in text
    assert "| total (this run, from process start) | 14 | 1.00 | |" in text
    assert "| synth | 100 | 1.00 | cached (from an earlier run) |" in text


def test_readme_lists_the_protocols_by_wall_time(tmp_path):
    """The protocols' own headers give the table; a cached protocols stage (times of another run) and
    reports without a wall time give none."""
    runner = pipeline.StageRunner(tmp_path / "markers")
    runner.seconds.update({"protocols": 50.0})
    runner.cached.update({"protocols": False})
    (tmp_path / "table1.md").write_text("# Table 1\n\nRegenerate: `x`. Dataset: `d` (profile p, seed 1). Wall time 31 s.\n")
    (tmp_path / "ladder.md").write_text("# Ladder\n\nRegenerate: `x`. Wall time 12 s.\n")
    (tmp_path / "table2.md").write_text("# Table 2\n\nno time here\n")
    text = pipeline.write_readme(tmp_path, runner, tmp_path / "ds", 60.0, "quick").read_text()
    assert "| [ladder](ladder.md) | 12 |\n| [table1](table1.md) | 31 |\n| sum | 43 |" in text
    assert "table2](table2.md)" not in text
    runner.cached["protocols"] = True
    assert "by protocol" not in pipeline.write_readme(tmp_path, runner, tmp_path / "ds", 60.0, "quick").read_text()


def test_profiles_side_by_side(tmp_path, cli):
    """reports/ and reports/<profile>/ each keep run.json; reports/profiles.md puts them side by side."""
    import json

    import pandas as pd

    def run(folder, profile, base, ms, wall):
        folder.mkdir(parents=True, exist_ok=True)
        pd.DataFrame({"method": ["base", "ms", "contour", "base"], "frames": [480, 480, 480, 60],
                      "mean_cm": [base, ms, 1.5 * base, 0.3],
                      "section": ["all", "all", "all", "category"]}).to_csv(folder / "table1.csv", index=False)
        runner = pipeline.StageRunner(tmp_path / "markers")
        runner.seconds.update({"synth": wall - 10, "protocols": 5.0})
        runner.cached.update({"synth": False, "protocols": True})
        runner.peak_bytes.update({"synth": 2 ** 31})
        return pipeline.write_readme(folder, runner, tmp_path / "ds", wall, profile)

    top = tmp_path / "reports"
    run(top, "default", 0.2, 0.16, 100.0)
    assert json.loads((top / "run.json").read_text())["stages"]["protocols"]["cached"] is True
    assert pipeline.write_profiles(top) is None                 # one profile: nothing to compare
    code, _, err = cli("reproduce", "--profiles-only", "--reports", top)
    assert code == 2 and "fewer than two" in err
    run(top / "paper", "paper", 0.25, 0.19, 300.0)
    assert pipeline.profiles_top(top / "paper") == top and pipeline.profiles_top(top) == top
    code, out, err = cli("reproduce", "--profiles-only", "--reports", top / "paper")
    assert code == 0, err
    text = (top / "profiles.md").read_text()
    assert "| | [default](./README.md) | [paper](paper/README.md) |" in text
    assert "| Table 1, ms: mean cm, primary metric | 0.16 (20.0% below Base) | 0.19 (24.0% below Base) |" in text
    assert "| Table 1, contour: mean cm, primary metric | 0.3 (50.0% above Base) | 0.375 (50.0% above Base) |" in text
    assert "| wall time of the last run (s, from process start) | 100 | 300 |" in text
    assert "| of which stages run (not cached) | 90 | 290 |" in text
    assert "| stage time behind these reports (s; cached stages counted with the run that made them) | 95 | 295 |" in text
    assert "| test frames (Table 1) | 480 | 480 |" in text
    (top / "broken").mkdir()
    (top / "broken" / "run.json").write_text("{not json")          # skipped, not a failure
    (top / "foreign").mkdir()
    (top / "foreign" / "run.json").write_text('{"profile": "x"}')
    assert "broken" not in pipeline.write_profiles(top).read_text() and pipeline._run_info(top / "foreign") is None


def test_profiles_read_reports_written_before_run_json(tmp_path):
    """An older run's folder has only its README: the facts are read back from it."""
    import pandas as pd

    (tmp_path / "paper").mkdir()
    (tmp_path / "paper" / "README.md").write_text(
        "# liplab reports\n\nGenerated by `liplab reproduce --profile paper` (`make reproduce`) on dataset `x`.\n\n"
        "| stage | seconds | peak memory (GiB) | |\n|---|---:|---:|---|\n| synth | 1500 | 3.10 |  |\n"
        "| protocols | 900 | 6.50 | cached (from an earlier run) |\n"
        "| between stages (process start, imports) | 9 | | |\n| total (this run, from process start) | 2400 | 6.50 | |\n")
    pd.DataFrame({"method": ["base"], "frames": [800], "mean_cm": [0.25], "section": ["all"]}).to_csv(
        tmp_path / "paper" / "table1.csv", index=False)
    info = pipeline._run_info(tmp_path / "paper")
    assert info["profile"] == "paper" and info["total_s"] == 2400 and info["stages"]["protocols"]["cached"]
    assert not info["stages"]["synth"]["cached"] and info["stages"]["synth"]["peak_gib"] == 3.1
    runner = pipeline.StageRunner(tmp_path / "markers")
    runner.seconds.update({"synth": 90.0})
    pd.DataFrame({"method": ["base"], "frames": [480], "mean_cm": [0.2], "section": ["all"]}).to_csv(
        tmp_path / "table1.csv", index=False)
    pipeline.write_readme(tmp_path, runner, tmp_path / "ds", 100.0, "default")
    text = pipeline.write_profiles(tmp_path).read_text()
    assert "| of which stages run (not cached) | 90 | 1500 |" in text and "| test frames (Table 1) | 480 | 800 |" in text


def test_readme_of_a_run_on_an_existing_dataset_names_that_command_and_its_profile(tmp_path):
    """`liplab reproduce --dataset D` did not generate D: its README says so, and run.json carries the
    dataset's own profile (it once said `--profile default` for a paper-scale dataset)."""
    import json

    runner = pipeline.StageRunner(tmp_path / "markers")
    runner.seconds.update({"protocols": 900.0})
    runner.cached["protocols"] = True
    out = tmp_path / "reports" / "paper"
    out.mkdir(parents=True)
    text = pipeline.write_readme(out, runner, tmp_path / "datasets" / "paper", 12.0, "paper", generated=False).read_text()
    assert "liplab reproduce --dataset" in text and "--profile" not in text and "(profile paper, from its provenance)" in text
    assert json.loads((out / "run.json").read_text())["profile"] == "paper"
    (out / "run.json").unlink()                       # read back from the README alone, as for older runs
    info = pipeline._run_info(out)
    assert info["profile"] == "paper" and info["stages"]["protocols"] == {"seconds": 900.0, "peak_gib": 0.0,
                                                                           "cached": True}
    gen = pipeline.write_readme(out, runner, tmp_path / "datasets" / "paper", 12.0, "paper").read_text()
    assert "`liplab reproduce --profile paper` (`make reproduce PROFILE=paper`)" in gen
