"""Import layering of the liplab package, read from the source with ``ast`` (nothing is imported).

Every ``import`` counts, at module level and inside functions alike: a function-local import is still a
dependency (it only moves the failure to run time), so it must not close a cycle either. Checked:

(a) no import cycle among liplab modules (package ``__init__`` modules included: importing a package runs
    its ``__init__``);
(b) the core layers -- ``liplab.geometry`` (pure numerics) and ``liplab.dataset`` (I/O) -- import none of
    the pipeline stages above them;
(c) only ``liplab.cli`` imports ``liplab.cli`` (the CLI is thin: it calls the library, never the reverse).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "liplab"

# Stages the core layers must not depend on (prefixes: a module or everything under it).
ABOVE_CORE = ("liplab.synth", "liplab.tracking", "liplab.inpaint", "liplab.contours", "liplab.evaluation",
              "liplab.correction", "liplab.cli", "liplab.bench")
CORE = ("liplab.geometry", "liplab.dataset")

# The command-line entry point ``python -m liplab`` is the CLI by definition.
ENTRY_POINTS = {("liplab.__main__", "liplab.cli")}

# Imports excused while a file is being rewritten, each (importer, imported); every rule
# below is checked on the graph without these edges. Remove an entry when its import is gone: the test
# fails on entries that no longer exist.
ALLOWED_FOR_NOW: set[tuple[str, str]] = set()


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _imports(path: Path, name: str, modules: dict[str, Path]) -> set[str]:
    """liplab modules imported anywhere in ``path`` (``from pkg import sub`` counts as importing ``pkg.sub``
    when ``sub`` is a module, else ``pkg``)."""
    is_pkg = path.name == "__init__.py"
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
            out.update(t for t in targets if t.split(".")[0] == "liplab")
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: resolve against this module's package
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[:len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod.split(".")[0] != "liplab":
                continue
            subs = [f"{mod}.{a.name}" for a in node.names if f"{mod}.{a.name}" in modules]
            if subs:
                out.update(subs)
            if len(subs) < len(node.names):
                out.add(mod)
    out.discard(name)
    return {m for m in out if m in modules}


@pytest.fixture(scope="module")
def full_graph() -> dict[str, set[str]]:
    modules = _modules()
    return {name: _imports(path, name, modules) for name, path in modules.items()}


@pytest.fixture(scope="module")
def graph(full_graph) -> dict[str, set[str]]:
    """The import graph without the edges excused in :data:`ALLOWED_FOR_NOW`."""
    return {m: {t for t in targets if (m, t) not in ALLOWED_FOR_NOW} for m, targets in full_graph.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each sorted."""
    index, low, stack, on_stack, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def _path(graph, a, b, within) -> list[str]:
    """A shortest import path a -> ... -> b inside ``within`` (for the failure message)."""
    prev, frontier = {a: None}, [a]
    while frontier:
        nxt = []
        for v in frontier:
            for w in sorted(graph[v] & within):
                if w not in prev:
                    prev[w] = v
                    nxt.append(w)
        frontier = nxt
    out, v = [], b
    while v is not None:
        out.append(v)
        v = prev.get(v)
    return out[::-1]


def test_the_graph_sees_function_local_imports(full_graph):
    # a canary for the parser: these imports exist only inside functions
    assert "liplab.geometry.mesh" in full_graph["liplab.geometry.lip_lines"]
    assert "liplab.dataset.validate" in full_graph["liplab.dataset.export_write"]
    # ``from package import module`` is an import of the module
    assert "liplab.dataset.export_author" in full_graph["liplab.dataset.export"]


def test_the_cycle_finder_finds_cycles():
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": set()}
    assert _cycles(g) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_allowed_for_now_lists_only_existing_imports(full_graph):
    stale = sorted((m, t) for m, t in ALLOWED_FOR_NOW if t not in full_graph.get(m, set()))
    assert not stale, f"ALLOWED_FOR_NOW lists imports that are gone (remove them): {stale}"


def test_no_import_cycles(graph):
    msgs = []
    for c in _cycles(graph):
        a, b = c[0], c[1]
        loop = _path(graph, a, b, set(c)) + _path(graph, b, a, set(c))[1:]
        msgs.append(f"{len(c)} modules: {' -> '.join(loop)}")
    assert not msgs, "import cycles:\n" + "\n".join(msgs)


def _under(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def test_core_layers_do_not_import_the_stages_above(graph):
    bad = sorted((m, t) for m, targets in graph.items() if any(_under(m, c) for c in CORE)
                 for t in targets if any(_under(t, p) for p in ABOVE_CORE))
    assert not bad, "core modules importing pipeline stages:\n" + "\n".join(f"{m} -> {t}" for m, t in bad)


def test_only_the_cli_imports_the_cli(graph):
    bad = sorted((m, t) for m, targets in graph.items() if not _under(m, "liplab.cli")
                 for t in targets if _under(t, "liplab.cli") and (m, t) not in ENTRY_POINTS)
    assert not bad, "modules outside liplab.cli importing it:\n" + "\n".join(f"{m} -> {t}" for m, t in bad)


# The method runs on real captures: its stages must not need the simulator. (liplab.contours is left out on
# purpose: contours/synthetic.py renders extra detector training images with the world's textures.)
METHOD = ("liplab.render", "liplab.inpaint", "liplab.tracking", "liplab.correction", "liplab.features",
          "liplab.regress", "liplab.geometry", "liplab.dataset")


def test_the_method_does_not_import_the_simulator(graph):
    bad = sorted((m, t) for m, targets in graph.items() if any(_under(m, p) for p in METHOD)
                 for t in targets if _under(t, "liplab.synth"))
    assert not bad, "method modules importing the simulator:\n" + "\n".join(f"{m} -> {t}" for m, t in bad)
