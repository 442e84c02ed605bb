"""The code's layering, read from the source alone (``ast``; no module under test is imported).

- no import cycle between the modules of ``core`` and ``episurf_viz``, counting every
  ``import`` anywhere in a file (function bodies and ``if TYPE_CHECKING:`` blocks too) and
  a package's ``__init__`` re-exports;
- ``core`` imports neither ``episurf_viz`` nor a viewer (``rerun``, ``viser``), and the view
  model (``episurf_viz/view/``) neither viewer nor their renderers;
- the viser panels (every module of ``episurf_viz/viser/`` but ``app.py`` and the package's
  ``__init__``) depend on ``episurf_viz.viser.app`` through what it passes them, never by
  importing it, and touch no private attribute of another object;
- ``core``'s packages (and root modules) in layers, lowest first (:data:`CORE_LAYERS`): a
  module imports only from its own package or a lower layer;
- ``episurf_viz`` in the layers of :data:`VIZ_LAYERS` the same way: the commands over the
  viewers and eval, over the view model, over the run (what a command builds and a viewer
  reads); so no module of ``run/`` or a viewer imports a command;
- no function is longer than 80 lines (numba kernels excepted).

Each test lists every violation it finds, one per line.
"""

from __future__ import annotations

import ast
import functools
from collections import deque
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("core", "episurf_viz")
MAX_FUNCTION_LINES = 80
NUMBA_DECORATORS = {"njit", "jit"}

#: ``core``'s units (a package, or a module at its root) in layers, lowest first, in the order
#: data flows: the leaves; the BOP reader and samples; the estimator's parameters; metrics,
#: models and the renderer; linking (before estimation); the estimator; the synthetic data;
#: training.
CORE_LAYERS: tuple[tuple[str, ...], ...] = (
    ("core", "core.errors", "core.trace"),
    ("core.plain_config",),
    ("core.kernels",),
    ("core.geometry",),
    ("core.data",),
    ("core.config",),
    ("core.metrics", "core.models", "core.render"),
    ("core.linking",),
    ("core.estimator",),
    ("core.synth",),
    ("core.training",),
)

#: ``episurf_viz``'s units in layers, lowest first: six floors.
VIZ_LAYERS: tuple[tuple[str, ...], ...] = (
    ("episurf_viz", "episurf_viz.run"),
    ("episurf_viz.view",),
    ("episurf_viz.eval", "episurf_viz.rerun", "episurf_viz.viser"),
    ("episurf_viz.commands",),
    ("episurf_viz.cli",),
    ("episurf_viz.__main__",),
)


@dataclass(frozen=True)
class Module:
    """A source file: its dotted name, path, and whether it is a package's ``__init__``."""

    name: str
    path: Path
    is_package: bool

    @property
    def rel(self) -> str:
        return self.path.relative_to(ROOT).as_posix()


@dataclass(frozen=True)
class Import:
    """One imported name, absolute: ``import a.b`` gives ``a.b`` (no ``names``); ``from a
    import x, y`` gives ``a`` with ``names`` ``("x", "y")``."""

    module: str
    names: tuple[str, ...]
    line: int

    def candidates(self) -> list[str]:
        """What this import may bind: the module and, for each name, ``module.name``."""
        return [self.module, *(f"{self.module}.{n}" for n in self.names if n != "*")]


@functools.cache
def modules() -> dict[str, Module]:
    """Every module of the packages by dotted name."""
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            is_package = parts[-1] == "__init__"
            if is_package:
                parts.pop()
            out[".".join(parts)] = Module(".".join(parts), path, is_package)
    return out


@functools.cache
def tree(path: Path) -> ast.Module:
    return ast.parse(path.read_text(), filename=str(path))


def _absolute(mod: Module, level: int, name: str | None) -> str:
    """The absolute module of a (possibly relative) ``from`` import in ``mod``."""
    if level == 0:
        return name or ""
    base = mod.name.split(".") if mod.is_package else mod.name.split(".")[:-1]
    base = base[: len(base) - (level - 1)]
    return ".".join(base + ([name] if name else []))


@functools.cache
def imports(name: str) -> tuple[Import, ...]:
    """Every import statement anywhere in module ``name``, resolved to absolute names."""
    mod = modules()[name]
    out = []
    for node in ast.walk(tree(mod.path)):
        if isinstance(node, ast.Import):
            out += [Import(alias.name, (), node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = tuple(alias.name for alias in node.names)
            out.append(Import(_absolute(mod, node.level, node.module), names, node.lineno))
    return tuple(sorted(out, key=lambda i: i.line))


def _matches(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def import_graph() -> dict[str, dict[str, int]]:
    """Module -> {imported module of the packages: line of the first such import}.

    ``from a import x`` is an edge to ``a.x`` where that is a module, else to ``a`` (a name
    that ``a`` defines or re-exports from its ``__init__``)."""
    known = modules()
    graph: dict[str, dict[str, int]] = {name: {} for name in known}
    for name in known:
        for imp in imports(name):
            targets = [imp.module] if not imp.names else []
            for n in imp.names:
                sub = f"{imp.module}.{n}"
                targets.append(sub if sub in known else imp.module)
            for t in targets:
                if t in known and t != name:
                    graph[name].setdefault(t, imp.line)
    return graph


def _reachable(graph: dict[str, dict[str, int]], start: str) -> set[str]:
    seen, todo = {start}, [start]
    while todo:
        for nxt in graph[todo.pop()]:
            if nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    return seen


def strongly_connected(graph: dict[str, dict[str, int]]) -> list[list[str]]:
    """The strongly connected components of more than one module, each sorted."""
    reach = {n: _reachable(graph, n) for n in graph}
    out, done = [], set()
    for n in sorted(graph):
        if n in done:
            continue
        comp = sorted(m for m in reach[n] if n in reach[m])
        done.update(comp)
        if len(comp) > 1:
            out.append(comp)
    return out


def shortest_cycle(graph: dict[str, dict[str, int]], comp: list[str]) -> list[str]:
    """A shortest import cycle through ``comp[0]`` inside the component, as
    ``module:line`` steps (the line of the import that leads to the next module)."""
    start, members = comp[0], set(comp)
    parent: dict[str, str] = {}
    todo = deque([start])
    while todo:
        cur = todo.popleft()
        for nxt in sorted(graph[cur]):
            if nxt == start:
                path = [cur]
                while path[-1] != start:
                    path.append(parent[path[-1]])
                path.reverse()
                steps = [
                    f"{a}:{graph[a][b]}" for a, b in zip(path, [*path[1:], start], strict=True)
                ]
                return [*steps, start]
            if nxt in members and nxt not in parent:
                parent[nxt] = cur
                todo.append(nxt)
    raise AssertionError(f"no cycle through {start}")


def forbidden_imports(under: str, forbidden: tuple[str, ...]) -> list[str]:
    """``module:line imports name`` for every import in the modules under package ``under``
    that names one of ``forbidden`` (a module or anything inside it)."""
    out = []
    for name in modules():
        if not _matches(name, under):
            continue
        for imp in imports(name):
            hits = {f for f in forbidden for c in imp.candidates() if _matches(c, f)}
            out += [f"{name}:{imp.line} imports {f}" for f in sorted(hits)]
    return out


def unit(name: str, depth: int = 2) -> str:
    """The unit of a module: its package ``depth`` names deep (``core.data.bop`` ->
    ``core.data``), or the module itself when it is shallower (``core.config``)."""
    return ".".join(name.split(".")[:depth])


def upward_imports(layers: tuple[tuple[str, ...], ...], under: str) -> list[str]:
    """``module:line imports target (layer i -> j)`` for every import under ``under`` from a
    unit to another of the same or a higher layer; also a unit that no layer lists."""
    rank = {u: i for i, units in enumerate(layers) for u in units}
    out = []
    for name, targets in import_graph().items():
        if not _matches(name, under):
            continue
        a = unit(name)
        if a not in rank:
            out.append(f"{name}: its unit {a} is in no layer")
            continue
        for target, line in sorted(targets.items()):
            b = unit(target)
            if not _matches(target, under) or a == b:
                continue
            if b not in rank or rank[b] >= rank[a]:
                out.append(f"{name}:{line} imports {target} (layer {rank[a]} -> {rank.get(b)})")
    return out


def _is_numba(decorator: ast.expr) -> bool:
    d = decorator.func if isinstance(decorator, ast.Call) else decorator
    name = d.attr if isinstance(d, ast.Attribute) else getattr(d, "id", None)
    return name in NUMBA_DECORATORS


def long_functions(max_lines: int) -> list[str]:
    """``module:line Qualified.name: N lines`` for every function (methods and nested
    functions too) longer than ``max_lines``, counted from ``def`` (decorators excluded) to
    its last line; functions decorated with numba's ``njit`` / ``jit`` are left out."""
    out = []

    def visit(node: ast.AST, prefix: str, mod: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                qual = f"{prefix}{child.name}"
                if not isinstance(child, ast.ClassDef):
                    n = child.end_lineno - child.lineno + 1
                    if n > max_lines and not any(map(_is_numba, child.decorator_list)):
                        out.append(f"{mod}:{child.lineno} {qual}: {n} lines")
                visit(child, f"{qual}.", mod)
            else:
                visit(child, prefix, mod)

    for name, mod in modules().items():
        visit(tree(mod.path), "", name)
    return out


def _private_of_another(node: ast.Attribute) -> bool:
    """``x._name`` (not a dunder) where ``x`` is not ``self``, ``cls`` or ``super()``."""
    attr = node.attr
    if not attr.startswith("_") or (attr.startswith("__") and attr.endswith("__")):
        return False
    v = node.value
    if isinstance(v, ast.Name) and v.id in ("self", "cls"):
        return False
    is_super = isinstance(v, ast.Call) and getattr(v.func, "id", None) == "super"
    return not is_super


# ------------------------------------------------------------------------------ tests


def test_the_module_list_is_complete():
    """The scan sees both packages and the modules the other tests name."""
    names = modules()
    for name in ("core", "core.estimator.estimate", "episurf_viz.view", "episurf_viz.viser.app"):
        assert name in names, name
    assert all(m.path.is_file() for m in names.values())


def test_there_is_no_import_cycle():
    graph = import_graph()
    assert sum(len(e) for e in graph.values()) > len(graph)  # the graph is not empty
    cycles = [
        f"{len(comp)} modules ({', '.join(comp)}); e.g. {' -> '.join(shortest_cycle(graph, comp))}"
        for comp in strongly_connected(graph)
    ]
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


def test_core_imports_no_viewer_and_the_view_model_no_renderer():
    bad = forbidden_imports("core", ("episurf_viz", "rerun", "viser"))
    bad += forbidden_imports(
        "episurf_viz.view", ("rerun", "viser", "episurf_viz.rerun", "episurf_viz.viser")
    )
    assert not bad, "forbidden imports:\n" + "\n".join(bad)


def test_core_imports_only_from_lower_layers():
    bad = upward_imports(CORE_LAYERS, "core")
    assert not bad, "imports that do not go down core's layers:\n" + "\n".join(bad)


def test_episurf_viz_imports_only_from_lower_layers():
    bad = upward_imports(VIZ_LAYERS, "episurf_viz")
    assert not bad, "imports that do not go down episurf_viz's layers:\n" + "\n".join(bad)


def test_viser_panels_do_not_import_the_app_or_touch_private_attributes():
    """Every module of ``episurf_viz/viser/`` but ``app.py``, the package's ``__init__``
    (which re-exports the app's debugger) and ``live.py`` (the page that hosts the debugger
    while a run is estimated)."""
    bad: set[tuple[str, int, str]] = set()
    for name, mod in modules().items():
        if not _matches(name, "episurf_viz.viser") or name in (
            "episurf_viz.viser",
            "episurf_viz.viser.app",
            "episurf_viz.viser.live",
        ):
            continue
        for imp in imports(name):
            if any(_matches(c, "episurf_viz.viser.app") for c in imp.candidates()):
                bad.add((name, imp.line, "imports episurf_viz.viser.app"))
        for node in ast.walk(tree(mod.path)):
            if isinstance(node, ast.Attribute) and _private_of_another(node):
                bad.add((name, node.lineno, f"uses {ast.unparse(node)}"))
    lines = [f"{name}:{line} {what}" for name, line, what in sorted(bad)]
    assert not lines, "viser panel violations:\n" + "\n".join(lines)


def test_no_function_is_longer_than_80_lines():
    bad = long_functions(MAX_FUNCTION_LINES)
    assert not bad, f"functions over {MAX_FUNCTION_LINES} lines:\n" + "\n".join(bad)


# ------------------------------------------------------------------------------ the checks


def _write(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def test_the_checks_find_cycles_forbidden_imports_and_long_functions(tmp_path, monkeypatch):
    """On a small made-up tree: a cycle through a package ``__init__`` re-export and a
    function-body import, relative imports, a forbidden ``from episurf_viz import rerun``
    and a long function (a numba one exempt)."""
    long_body = "".join(f"    x{i} = {i}\n" for i in range(80))
    _write(
        tmp_path,
        {
            "core/__init__.py": "",
            "core/a.py": "def f():\n    from core.pkg import g\n",
            "core/pkg/__init__.py": "from .b import g\n",
            "core/pkg/b.py": "from .. import a\ng = 1\n",
            "core/c.py": "from episurf_viz import rerun\nimport core.pkg.b\n",
            "core/long.py": f"@dec\ndef slow():\n{long_body}\n@numba.njit(cache=True)\n"
            f"def kernel():\n{long_body}",
            "episurf_viz/__init__.py": "",
            "episurf_viz/rerun.py": "",
        },
    )
    monkeypatch.setitem(globals(), "ROOT", tmp_path)
    for cached in (modules, tree, imports):
        cached.cache_clear()
    try:
        graph = import_graph()
        assert graph["core.pkg.b"] == {"core.a": 1}  # `from .. import a` is the module
        assert graph["core.c"] == {"episurf_viz.rerun": 1, "core.pkg.b": 2}
        assert strongly_connected(graph) == [["core.a", "core.pkg", "core.pkg.b"]]
        cycle = shortest_cycle(graph, ["core.a", "core.pkg", "core.pkg.b"])
        assert cycle == ["core.a:2", "core.pkg:1", "core.pkg.b:1", "core.a"]
        bad = forbidden_imports("core", ("episurf_viz", "rerun"))
        assert bad == ["core.c:1 imports episurf_viz"]
        assert forbidden_imports("core", ("episurf_viz.rerun",)) == [
            "core.c:1 imports episurf_viz.rerun"
        ]
        assert long_functions(80) == ["core.long:2 slow: 81 lines"]
        layers = (("core", "core.pkg"), ("core.a", "core.c", "core.long"))
        assert upward_imports(layers, "core") == ["core.pkg.b:1 imports core.a (layer 0 -> 1)"]
        assert upward_imports(layers[1:], "core")[0] == "core: its unit core is in no layer"
    finally:
        for cached in (modules, tree, imports):
            cached.cache_clear()


def test_private_attributes_of_other_objects_are_found():
    src = "self._a\ncls._b\nsuper()._c\nobj.__dict__\nobj._d\nself.app._e\n"
    found = [
        ast.unparse(n)
        for n in ast.walk(ast.parse(src))
        if isinstance(n, ast.Attribute) and _private_of_another(n)
    ]
    assert sorted(found) == ["obj._d", "self.app._e"]
