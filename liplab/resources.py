"""Files liplab ships: the dataset recipes and the evaluation protocols (package data).

They live in the package (``liplab/data/recipes/*.toml``, ``liplab/data/protocols/*.toml``), so a
non-editable ``pip install .`` finds them; the repository's top-level ``datasets/`` and
``evaluation/`` folders hold links to the same files for users browsing or editing them.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from liplab.errors import InputError


def _dir(kind: str) -> Path:
    return Path(str(resources.files("liplab") / "data" / kind))


def recipe(name: str = "default") -> Path:
    """Path of a shipped recipe (``default``)."""
    p = _dir("recipes") / f"{name}.toml"
    if not p.is_file():
        raise InputError(f"liplab ships no recipe {name!r} (has: {', '.join(recipe_names())})")
    return p


def recipe_names() -> list[str]:
    return sorted(p.stem for p in _dir("recipes").glob("*.toml"))


def protocol_dir() -> Path:
    """The folder of the shipped evaluation protocols (``<name>.toml``)."""
    return _dir("protocols")


def protocol_names() -> list[str]:
    return sorted(p.stem for p in protocol_dir().glob("*.toml"))
