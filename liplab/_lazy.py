"""Lazy package exports (PEP 562): ``name -> submodule`` resolved on first attribute access."""

from __future__ import annotations

import importlib


def lazy_exports(package: str, namespace: dict, homes: dict[str, str]):
    """``(__getattr__, __dir__)`` for package ``package`` whose names live in submodules ``homes[name]``;
    a resolved name is cached in the package's ``namespace`` (its ``globals()``)."""

    def __getattr__(name):
        if name in homes:
            value = getattr(importlib.import_module(f"{package}.{homes[name]}"), name)
            namespace[name] = value
            return value
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__():
        return sorted(set(namespace) | set(homes))

    return __getattr__, __dir__
