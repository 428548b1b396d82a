"""The bad-input corpus (tests/bad_inputs/cases.toml): every row runs the CLI on one bad input.

A row names the command (``cmd``, with placeholders), the input it gets (``input``: a generator of
tests/bad_inputs/inputs.py and its parameters), the dataset it runs against (``dataset``: the shared tiny
dataset, a fresh copy of it with a ``damage``, a read-only copy, or a copy of the quick dataset), the
exit code and a fragment of the message. Each case asserts the exit code, that the message is one
line (no traceback, no "internal error") and that nothing changed: the hash manifest of the dataset it
ran against and of its own folder (inputs, outputs) is the same before and after.

Placeholders: {ds} dataset, {in} the generated input, {tmp} the case's folder, {quick} the quick dataset
copy, {root} the repository.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from bad_inputs import inputs  # tests/ is on sys.path (rootdir conftest)

HERE = Path(__file__).resolve().parent / "bad_inputs"
CASES = tomllib.loads((HERE / "cases.toml").read_text(encoding="utf-8"))["case"]
CATEGORIES = {"missing", "empty", "truncated", "corrupt", "nan-inf", "shape", "index", "mismatch",
              "path-escape", "pickle", "read-only", "unicode", "range", "type", "dataset-files", "rules"}


def manifest(*roots: Path) -> dict:
    """{path: sha256 | 'dir' | 'link -> target'} of everything under ``roots`` (hidden entries too)."""
    out = {}
    for root in roots:
        for dirpath, dirnames, filenames in os.walk(root):
            d = Path(dirpath)
            out[str(d)] = "dir"
            for name in dirnames + filenames:
                p = d / name
                if p.is_symlink():
                    out[str(p)] = f"link -> {os.readlink(p)}"
                elif p.is_file():
                    out[str(p)] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def _run_inprocess(argv, capfd):
    """The CLI in this process; output captured at the file descriptors, so what a C library (OpenCV,
    USD) prints counts too."""
    from liplab.cli import main

    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 2
    out, err = capfd.readouterr()
    return code, out, err


def _run_subprocess(argv, prefix=()):
    env = dict(os.environ, LIPLAB_PROGRESS="0")
    r = subprocess.run([*prefix, sys.executable, "-m", "liplab", *map(str, argv)], capture_output=True,
                       text=True, env=env, timeout=300)
    return r.returncode, r.stdout, r.stderr


def _read_only(path: Path, on: bool) -> None:
    for dirpath, dirnames, filenames in os.walk(path):
        for name in filenames:
            os.chmod(Path(dirpath) / name, 0o444 if on else 0o644)
        os.chmod(dirpath, 0o555 if on else 0o755)


def _read_only_runner():
    """How to run a command that must meet a read-only dataset: in-process (chmod is enough), or, as
    root (who ignores permission bits), in a subprocess without the capabilities that let root write
    anywhere (setpriv drops CAP_DAC_OVERRIDE: root then obeys the bits it owns). None: impossible here."""
    if os.geteuid() != 0:
        return "inprocess"
    if shutil.which("setpriv"):
        probe = Path(__import__("tempfile").mkdtemp())
        try:
            os.chmod(probe, 0o555)
            r = subprocess.run(["setpriv", "--bounding-set=-dac_override,-dac_read_search", "sh", "-c",
                                f"touch {probe}/x"], capture_output=True)
            if r.returncode != 0 and not (probe / "x").exists():
                return ("setpriv", "--bounding-set=-dac_override,-dac_read_search")
        finally:
            os.chmod(probe, 0o755)
            shutil.rmtree(probe, ignore_errors=True)
    return None


@pytest.fixture(scope="session")
def tiny(tmp_path_factory):
    from liplab.cli import main

    def run(*argv):
        code = main([str(a) for a in argv])
        return code, "", ""

    return inputs.build_tiny(run, tmp_path_factory.mktemp("tiny"))


@pytest.fixture(scope="session")
def quick_copy(quick_dataset, tmp_path_factory):
    dst = tmp_path_factory.mktemp("quick") / "ds"
    shutil.copytree(quick_dataset, dst, symlinks=True)
    return dst


def test_corpus_covers_the_categories():
    ids = [c["id"] for c in CASES]
    assert len(ids) == len(set(ids)), "case ids must be unique"
    assert len(CASES) >= 60
    assert CATEGORIES <= {c["category"] for c in CASES}, CATEGORIES - {c["category"] for c in CASES}
    assert {c["category"] for c in CASES} <= CATEGORIES


@pytest.mark.parametrize("case", CASES, ids=[c["id"] for c in CASES])
def test_bad_input(case, tiny, request, tmp_path, capfd):
    kind = case.get("dataset", "tiny")
    work = tmp_path / "case"
    work.mkdir()
    runner = "inprocess"
    if kind == "tiny":
        ds = tiny
    elif kind == "quick":
        ds = request.getfixturevalue("quick_copy")
    else:  # a copy of its own: damaged or read-only
        ds = tmp_path / "ds"
        base = request.getfixturevalue("quick_dataset") if case.get("base") == "quick" else tiny
        shutil.copytree(base, ds)
        if case.get("damage"):
            inputs.damage(ds, case["damage"])
        if kind == "readonly":
            runner = _read_only_runner()
            if runner is None:
                pytest.skip("cannot make a folder read-only for this user (root without setpriv)")
    ctx = {"ds": ds, "tmp": work, "root": inputs.ROOT, "quick": ds if kind == "quick" else ""}
    if "input" in case:
        ctx["in"] = inputs.make(case["input"], work / "in")
    if "link" in case:  # a symlink (e.g. onto a dataset's own layer): [name, target]
        name, target = case["link"]
        (work / name).symlink_to(target.format(**ctx))
    argv = [str(a).format(**ctx) for a in case["cmd"]]
    if kind == "readonly":
        _read_only(ds, True)
    before = manifest(ds, work)
    capfd.readouterr()  # what the fixtures printed (e.g. generating the quick dataset) is not the case's
    try:
        if runner == "inprocess":
            code, out, err = _run_inprocess(argv, capfd)
        else:
            code, out, err = _run_subprocess(argv, prefix=runner)
    finally:
        if kind == "readonly":
            _read_only(ds, False)
    after = manifest(ds, work)

    want = case.get("exit", 2)
    text = out + err
    assert "Traceback" not in text and "internal error" not in text, text
    assert code == want, f"exit {code}, expected {want}: {text}"
    if want == 2:
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("liplab: error: "), err
        assert case["message"] in lines[0], lines[0]
    else:  # validate: exit 1, its report on stdout names the defect
        assert any(case["message"] in line for line in out.splitlines()), out
    assert after == before, _diff(before, after)


def _diff(before: dict, after: dict) -> str:
    added = sorted(set(after) - set(before))
    removed = sorted(set(before) - set(after))
    changed = sorted(k for k in set(before) & set(after) if before[k] != after[k])
    return f"files changed: added {added[:5]}, removed {removed[:5]}, changed {changed[:5]}"
