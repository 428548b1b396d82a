"""Shared pytest fixtures."""

from __future__ import annotations

import os

import pytest
from hypothesis import HealthCheck, settings

# CI may run on a busy machine: property tests get no per-example deadline and no too-slow health check
# (both measure wall time), and draw their examples from a fixed seed, so a run is the same on any machine.
settings.register_profile("liplab", deadline=None, derandomize=True,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("liplab")

os.environ.setdefault("LIPLAB_PROGRESS", "0")


@pytest.fixture
def cli(capsys):
    """Run the `liplab` CLI in-process as a user would; return (exit code, stdout, stderr)."""
    from liplab.cli import main

    def _run(*argv: str):
        try:
            code = main([str(a) for a in argv])
        except SystemExit as exc:  # argparse errors / --help
            code = exc.code if isinstance(exc.code, int) else 2
        out, err = capsys.readouterr()
        return code, out, err

    return _run


def _synth_key() -> str:
    """Content hash of the synthetic world's code and recipe: a cached test dataset is reused only
    while neither changed."""
    import hashlib
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for p in sorted((root / "liplab" / "synth").glob("*.py")) + sorted((root / "liplab" / "dataset").glob("*.py")) \
            + [root / "datasets" / "default.toml"]:
        h.update(p.read_bytes())
    return h.hexdigest()[:12]


def ensure_quick(subjects: str = "S1,S4,S5"):
    """Path of a quick-profile dataset of ``subjects`` generated once per code version (cached in the
    system temp folder, keyed by a hash of liplab/synth, liplab/dataset and the recipe)."""
    import fcntl
    import tempfile
    from pathlib import Path

    from liplab.synth.generate import generate

    base = Path(tempfile.gettempdir()) / "liplab-test-data"
    base.mkdir(exist_ok=True)
    out = base / f"quick-{subjects.replace(',', '')}-{_synth_key()}"
    with open(base / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (out / "dataset.usda").exists():
            recipe = Path(__file__).resolve().parents[1] / "datasets" / "default.toml"
            generate(recipe, out, profile="quick", subjects=subjects.split(","), overwrite=True)
    return out


@pytest.fixture(scope="session")
def quick_dataset():
    """A generated quick dataset (S1, S4, S5); read-only: copy it before writing."""
    return ensure_quick()
