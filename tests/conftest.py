"""Shared pytest fixtures."""

from __future__ import annotations

import os

import pytest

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
