"""The shape of the package (docs/architecture.md): slicejax's import graph has no cycle, and
the pure core reaches no edge (file formats, plotting, CLIs, networking) and touches no file.

The graph is read from the source (ast), with every import a module makes, at its top or
inside a function, so that a lazy import counts as much as an eager one. Imports under
``if TYPE_CHECKING:`` are left out: they never run.
"""

from __future__ import annotations

import ast
from pathlib import Path

import slicejax

PACKAGE = Path(slicejax.__file__).resolve().parent

CORE = (
    "slicejax",  # the package's __init__ (version only)
    "slicejax._jit",
    "slicejax._lazy",
    "slicejax.brdf",
    "slicejax.defaults",
    "slicejax.errors",
    "slicejax.fit._fit",
    "slicejax.fit._points",
    "slicejax.fit.mcmc",
    "slicejax.grid",
    "slicejax.interp1d",
    "slicejax.measured",
    "slicejax.method",
    "slicejax.metrics",
    "slicejax.models",
    "slicejax.optimise",
    "slicejax.pipeline",
    "slicejax.reconstruct",
    "slicejax.sampling",
    "slicejax.sensitivity",
    "slicejax.slices",
    "slicejax.transform",
    "slicejax.uncertainty",
)
"""Core modules; a name also covers its submodules (``slicejax.models.kurt``,
``slicejax.reconstruct.pointwise``), except for ``slicejax`` itself."""

EDGE_LIBRARIES = ("h5py", "matplotlib", "argparse", "socket", "dask")
EDGE_MODULES = ("slicejax.io", "slicejax.cli", "slicejax.study", "slicejax.runner",
                "slicejax.plotting", "slicejax.baselines.tune_rbf")
"""Edge modules (with their submodules); any ``*.cli`` or ``*.__main__`` module is one too."""

FILE_CALLS = {"open", "read_text", "write_text", "read_bytes", "write_bytes", "unlink", "mkdir",
              "rmdir", "rename", "replace", "touch", "memmap", "fromfile", "tofile", "savez",
              "savez_compressed", "savetxt", "loadtxt", "genfromtxt", "fsync", "mkstemp",
              "NamedTemporaryFile", "TemporaryDirectory"}
"""Calls that touch files (names of functions or methods); ``str.replace`` shares a name
with ``Path.replace``, so ``replace`` counts only on ``os``/``shutil`` or a path."""
OWNER_CALLS = {"os": {"remove", "removedirs", "makedirs", "listdir", "scandir", "walk", "open"},
               "np": {"load", "save"}, "numpy": {"load", "save"}}
"""File calls whose names are too common alone: counted on these modules only."""
FILE_MODULES = ("pickle", "shelve", "tempfile", "shutil", "io", "pathlib", "glob")


def _modules() -> dict[str, Path]:
    out = {}
    for p in sorted(PACKAGE.rglob("*.py")):
        parts = ("slicejax",) + p.relative_to(PACKAGE).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


MODULES = _modules()


def _within(name: str, prefixes) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def is_core(name: str) -> bool:
    return name == "slicejax" or _within(name, tuple(c for c in CORE if c != "slicejax"))


def is_edge(name: str) -> bool:
    last = name.rsplit(".", 1)[-1]
    return (_within(name, EDGE_LIBRARIES) or _within(name, EDGE_MODULES)
            or (name.startswith("slicejax.") and last in ("cli", "__main__")))


def _type_checking_only(tree: ast.AST) -> set[int]:
    """ids of the import nodes under ``if TYPE_CHECKING:``."""
    skip = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If):
            t = node.test
            name = t.id if isinstance(t, ast.Name) else t.attr if isinstance(t, ast.Attribute) else None
            if name == "TYPE_CHECKING":
                skip |= {id(n) for b in node.body for n in ast.walk(b)}
    return skip


def imports_of(name: str) -> dict[str, int]:
    """The modules ``name`` imports (slicejax modules resolved to the module a name lives
    in, others by their full dotted name), each with the first line that imports it."""
    path = MODULES[name]
    tree = ast.parse(path.read_text(), str(path))
    skip = _type_checking_only(tree)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: dict[str, int] = {}

    def add(mod: str, line: int):
        out.setdefault(mod, line)

    for node in ast.walk(tree):
        if id(node) in skip:
            continue
        if isinstance(node, ast.Import):
            for a in node.names:
                add(_resolve(a.name), node.lineno)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[: len(anchor) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            for a in node.names:
                sub = f"{base}.{a.name}"
                add(sub if sub in MODULES else _resolve(base), node.lineno)
    out.pop(name, None)
    return out


def _resolve(mod: str) -> str:
    """A slicejax module name as the module that holds it (``slicejax.x.y`` where ``y`` is
    a name in ``slicejax/x.py``); other names as they are."""
    if not mod.startswith("slicejax"):
        return mod
    while mod not in MODULES and "." in mod:
        mod = mod.rpartition(".")[0]
    return mod


GRAPH = {m: imports_of(m) for m in MODULES}


def _cycles(graph: dict[str, dict]) -> list[list[str]]:
    """One cycle (a list of modules, the first repeated at the end) per strongly connected
    component of more than one module (Tarjan)."""
    index, low, stack, on, comps = {}, {}, [], set(), []

    def strong(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in graph:
                continue
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                comps.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            strong(v)
    return [_cycle_through(comp[0], set(comp), graph) for comp in comps]


def _cycle_through(start: str, inside: set, graph) -> list[str]:
    """A shortest import chain from ``start`` back to it, through ``inside``."""
    prev, todo = {start: None}, [start]
    while todo:
        nxt = []
        for v in todo:
            for w in graph[v]:
                if w == start:
                    path = [v]
                    while prev[path[-1]] is not None:
                        path.append(prev[path[-1]])
                    return path[::-1] + [start]
                if w in inside and w not in prev:
                    prev[w] = v
                    nxt.append(w)
        todo = nxt
    raise AssertionError(f"{start} is on no cycle")


def _edge_path(start: str) -> list[str] | None:
    """The shortest import chain from ``start`` to an edge module or library, if any."""
    prev, todo = {start: None}, [start]
    while todo:
        nxt = []
        for v in todo:
            for w in GRAPH.get(v, ()):
                if w in prev:
                    continue
                prev[w] = v
                if is_edge(w):
                    path = [w]
                    while prev[path[-1]] is not None:
                        path.append(prev[path[-1]])
                    return path[::-1]
                if w in GRAPH:
                    nxt.append(w)
        todo = nxt
    return None


def _chain(path: list[str]) -> str:
    steps = [f"{a} (line {GRAPH[a][b]})" for a, b in zip(path, path[1:])]
    return " -> ".join(steps + [path[-1]])


def test_the_core_list_names_modules():
    missing = [c for c in CORE if not any(m == c or m.startswith(c + ".") for m in MODULES)]
    assert not missing, f"CORE names no module: {missing}"


def test_no_import_cycle():
    cycles = _cycles(GRAPH)
    assert not cycles, "import cycles:\n" + "\n".join(_chain(c) for c in cycles)


def test_the_core_imports_no_edge():
    bad = [p for m in MODULES if is_core(m) and (p := _edge_path(m)) is not None]
    assert not bad, "core modules reaching an edge:\n" + "\n".join(_chain(p) for p in bad)


def _file_access(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(), str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            f = node.func
            if isinstance(f, ast.Name) and f.id in FILE_CALLS:
                found.append(f"line {node.lineno}: {f.id}()")
            elif isinstance(f, ast.Attribute) and f.attr in FILE_CALLS:
                owner = f.value.id if isinstance(f.value, ast.Name) else ""
                if f.attr == "replace" and owner not in ("os", "shutil"):
                    continue  # str.replace, dataclasses.replace, NamedTuple._replace
                found.append(f"line {node.lineno}: .{f.attr}()")
            elif isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name) \
                    and f.attr in OWNER_CALLS.get(f.value.id, ()):
                found.append(f"line {node.lineno}: {f.value.id}.{f.attr}()")
    return found


def test_the_core_touches_no_file():
    bad = {m: _file_access(MODULES[m]) + [f"imports {i}" for i in GRAPH[m] if _within(i, FILE_MODULES)]
           for m in MODULES if is_core(m)}
    bad = {m: v for m, v in bad.items() if v}
    assert not bad, "file access in the core:\n" + "\n".join(f"{m}: {', '.join(v)}" for m, v in bad.items())


def test_the_graph_reader():
    """A function-level import counts; a relative one resolves; a name resolves to its module."""
    assert "slicejax.reconstruct.lattice" in GRAPH["slicejax.reconstruct.pointwise"]  # a package-internal import
    assert "slicejax.models.kurt" in GRAPH["slicejax.models"]  # from .kurt import ...
    assert "slicejax._jit" in GRAPH["slicejax.brdf"]  # from slicejax._jit import backend_jit
    assert is_edge("slicejax.render.cli") and is_edge("h5py._hl") and not is_edge("slicejax.render")
    assert is_core("slicejax.models.kurt") and not is_core("slicejax.io.reference")
    assert _cycles({"a": {"b": 1}, "b": {"c": 1}, "c": {"a": 1}, "d": {"a": 1}}) == [["a", "b", "c", "a"]]
