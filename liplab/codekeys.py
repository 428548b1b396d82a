"""Content keys of liplab's own code: a cache entry (a pipeline stage, a trained model) is reused
only while the source of every liplab module it depends on is unchanged.

A module's dependencies are its **import closure**: every liplab module it imports, at module level
or inside a function, transitively (found by parsing the sources, nothing is imported).
"""

from __future__ import annotations

import ast
import functools
import hashlib
from pathlib import Path

from liplab.errors import InputError

PACKAGE = Path(__file__).resolve().parent

def _module_file(name: str) -> Path | None:
    rel = name.split(".")[1:]
    base = PACKAGE.joinpath(*rel)
    for cand in (base.with_suffix(".py"), base / "__init__.py"):
        if cand.is_file():
            return cand
    return None


@functools.lru_cache(maxsize=None)
def _imports_of(path: Path, module: str) -> frozenset[str]:
    """liplab modules a source file imports (module level and inside functions), resolved to files.
    Parsed once per process (closures overlap: the stages' closures visit ~600 modules, ~170 files)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    pkg = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")
                base = base[:len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            names = [mod] + [f"{mod}.{a.name}" for a in node.names]
        else:
            continue
        for n in names:
            if n == "liplab" or n.startswith("liplab."):
                # the module itself and every package on the way (their __init__ runs on import)
                parts = n.split(".")
                for k in range(1, len(parts) + 1):
                    if _module_file(".".join(parts[:k])) is not None:
                        out.add(".".join(parts[:k]))
    return frozenset(out)


@functools.lru_cache(maxsize=None)
def import_closure(module: str) -> frozenset[str]:
    """Every liplab module that importing ``module`` (and calling its functions) can load."""
    seen, todo = set(), [module]
    while todo:
        m = todo.pop()
        if m in seen:
            continue
        f = _module_file(m)
        if f is None:
            continue
        seen.add(m)
        todo.extend(_imports_of(f, m) - seen)
    return frozenset(seen)


def code_key(*modules: str) -> str:
    """Content hash of the sources of the import closures of ``modules``."""
    h = hashlib.sha256()
    for m in sorted(set().union(*(import_closure(x) for x in modules))):
        f = _module_file(m)
        if f is None:  # e.g. a source file moved or deleted while a long job runs
            raise InputError(f"liplab module {m} has no source file under {PACKAGE}: was the code changed "
                             f"while this job ran? Rerun it")
        h.update(m.encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:20]


