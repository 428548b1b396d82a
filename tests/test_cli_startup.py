"""The command line starts fast: building the parser (``liplab --help``, and the start of every command)
loads no heavy library, and the packages' lazy exports agree with what the code keys see."""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

HEAVY = ("sklearn", "pxr", "open3d", "cv2", "scipy.sparse", "pandas", "tqdm", "liplab.correction.model",
         "liplab.dataset.dataset")


def test_help_loads_no_heavy_library():
    code = ("import sys, contextlib, io\n"
            "from liplab.cli import build_parser\n"
            "build_parser()\n"
            f"print(','.join(m for m in {HEAVY!r} if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "", f"building the parser imports {out}"


def _type_checking_names(init: Path) -> dict[str, str]:
    tree = ast.parse(init.read_text())
    names = {}
    for node in tree.body:
        if isinstance(node, ast.If) and getattr(node.test, "id", None) == "TYPE_CHECKING":
            for imp in node.body:
                for a in imp.names:
                    names[a.name] = imp.module.rsplit(".", 1)[1]
    return names


@pytest.mark.parametrize("package", ["liplab.correction", "liplab.dataset"])
def test_lazy_exports_match_their_static_imports(package):
    mod = importlib.import_module(package)
    static = _type_checking_names(Path(mod.__file__))
    assert static == mod._HOME
    for name, home in mod._HOME.items():
        assert getattr(mod, name) is getattr(importlib.import_module(f"{package}.{home}"), name)
    with pytest.raises(AttributeError):
        getattr(mod, "no_such_name")


def test_code_key_closure_sees_through_lazy_packages():
    from liplab.codekeys import import_closure

    closure = import_closure("liplab.stages")
    assert {"liplab.correction.stage", "liplab.correction.model", "liplab.dataset.dataset"} <= closure


def test_converters_load_only_what_they_need(tmp_path):
    """A `convert meshes` of binary PLY files (the plain-files export's) loads neither Open3D nor pandas nor
    tqdm (no progress bar without a terminal): seconds per call in a script that makes hundreds."""
    import os

    import numpy as np

    from liplab.dataset.meshio import write_ply

    (tmp_path / "m").mkdir()
    pts = np.random.default_rng(0).normal(size=(2, 4, 3))
    for i in range(2):
        write_ply(tmp_path / "m" / f"{i}.ply", pts[i], np.array([[0, 1, 2], [0, 2, 3]]))
    code = ("import sys\n"
            "from liplab.cli import main\n"
            f"assert main(['convert', 'meshes', {str(tmp_path / 'm')!r}, '--dataset', {str(tmp_path / 'ds')!r}, "
            "'--subject', 'S', '--take', 'T']) == 0\n"
            "print('loaded:' + ','.join(m for m in ('open3d', 'pandas', 'tqdm') if m in sys.modules))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "LIPLAB_PROGRESS": "0"}).stdout
    assert out.strip().splitlines()[-1] == "loaded:", out
