"""Import layout of the package: no import cycles, no private names borrowed across modules.

Every module of ``magheading`` is parsed with :mod:`ast` (nothing is imported).  Each import
becomes an edge of the package's module graph, tagged by where it runs:

``module``
    at import time (module body, class bodies, ``try``/``if`` blocks at module level);
``function``
    inside a function or lambda, i.e. only when that code is called;
``typing``
    under ``if TYPE_CHECKING:`` (never at run time).

Relative imports are resolved against the importing module's package, and ``from pkg import
name`` points at the submodule ``pkg.name`` when there is one.  Only imports of ``magheading``
itself are edges.

The rules checked:

* no cycle among ``module`` edges anywhere in the package (a cycle closed only by a
  function-level import is tolerated package-wide, for now);
* no cycle of any kind inside :mod:`magheading.field`;
* no module imports a private name (leading underscore, not a dunder) from another module.
  A private *submodule* (``_jit``) may be imported from inside its own package.

The package-wide rules carry lists of tolerated violations (for code under active refactoring).
A violation not on a list fails; an entry that no longer occurs also fails, so the lists only
shrink.  Both lists are empty now.
"""

from __future__ import annotations

import ast
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import magheading

PACKAGE = "magheading"
PACKAGE_DIR = Path(magheading.__file__).resolve().parent
REPO_DIR = PACKAGE_DIR.parent

#: (importing file, private name) pairs tolerated for now.  Empty: the estimation refactoring
#: removed the last ones.  Add an entry only with a plan to remove it; a stale entry fails.
KNOWN_PRIVATE_IMPORTS: frozenset[tuple[str, str]] = frozenset()

#: Cycles among module-level imports tolerated for now (each a set of modules).  Empty.
KNOWN_MODULE_CYCLES: frozenset[frozenset[str]] = frozenset()


@dataclass(frozen=True)
class Edge:
    source: str
    target: str
    kind: str  # "module", "function" or "typing"
    line: int


@dataclass(frozen=True)
class PrivateImport:
    source: str
    origin: str
    name: str
    kind: str
    line: int


@dataclass(frozen=True)
class ImportScan:
    files: Mapping[str, Path]  # module name -> file
    edges: tuple[Edge, ...]
    private: tuple[PrivateImport, ...]

    def graph(self, kinds: Iterable[str], within: str | None = None) -> dict[str, set[str]]:
        kinds = set(kinds)
        adj: dict[str, set[str]] = {m: set() for m in self.files if _inside(m, within)}
        for e in self.edges:
            if e.kind in kinds and e.source in adj and e.target in adj:
                adj[e.source].add(e.target)
        return adj


def _inside(module: str, package: str | None) -> bool:
    return package is None or module == package or module.startswith(package + ".")


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _module_files(package_dir: Path, package: str) -> dict[str, Path]:
    out: dict[str, Path] = {}
    for path in sorted(package_dir.rglob("*.py")):
        rel = path.relative_to(package_dir).with_suffix("")
        if "__pycache__" in rel.parts:
            continue
        parts = [package, *rel.parts]
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


class _ImportCollector(ast.NodeVisitor):
    """Imports of one module as (resolved module, imported names, kind, line)."""

    def __init__(self, module: str, is_package: bool, package: str) -> None:
        self.base = module.split(".") if is_package else module.split(".")[:-1]
        self.package = package
        self.functions = 0
        self.typing = 0
        self.found: list[tuple[str, list[str], str, int]] = []

    def _kind(self) -> str:
        if self.functions:
            return "function"
        return "typing" if self.typing else "module"

    def _ours(self, module: str) -> bool:
        return module == self.package or module.startswith(self.package + ".")

    def _deferred(self, node: ast.AST) -> None:
        self.functions += 1
        self.generic_visit(node)
        self.functions -= 1

    visit_FunctionDef = visit_AsyncFunctionDef = visit_Lambda = _deferred

    def visit_If(self, node: ast.If) -> None:
        test = node.test
        type_checking = (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
            isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
        )
        if not type_checking:
            self.generic_visit(node)
            return
        self.visit(test)
        self.typing += 1
        for child in node.body:
            self.visit(child)
        self.typing -= 1
        for child in node.orelse:
            self.visit(child)

    def visit_Import(self, node: ast.Import) -> None:
        for alias in node.names:
            if self._ours(alias.name):
                self.found.append((alias.name, [], self._kind(), node.lineno))

    def visit_ImportFrom(self, node: ast.ImportFrom) -> None:
        if node.level:
            keep = len(self.base) - (node.level - 1)
            parts = self.base[:keep] + ([node.module] if node.module else [])
            module = ".".join(parts)
        else:
            module = node.module or ""
        if self._ours(module):
            names = [a.name for a in node.names]
            self.found.append((module, names, self._kind(), node.lineno))


def scan_imports(package_dir: Path = PACKAGE_DIR, package: str = PACKAGE) -> ImportScan:
    """Parse every module under ``package_dir`` and collect its in-package imports."""
    files = _module_files(package_dir, package)
    edges: list[Edge] = []
    private: list[PrivateImport] = []
    for module, path in files.items():
        collector = _ImportCollector(module, path.name == "__init__.py", package)
        collector.visit(ast.parse(path.read_text(encoding="utf-8"), filename=str(path)))
        importer_pkg = ".".join(collector.base)
        for target, names, kind, line in collector.found:
            submodules = [n for n in names if f"{target}.{n}" in files]
            # `from pkg import sub` loads pkg as well; count it only when a plain name is taken
            if target in files and (not names or len(submodules) < len(names)):
                edges.append(Edge(module, target, kind, line))
            for name in names:
                if name in submodules:
                    edges.append(Edge(module, f"{target}.{name}", kind, line))
                    if _is_private(name) and not _inside(importer_pkg, target):
                        private.append(PrivateImport(module, target, name, kind, line))
                elif _is_private(name) and target != module:
                    private.append(PrivateImport(module, target, name, kind, line))
            # a private module (``pkg._impl``) is for its own package only
            parts = target.split(".")
            for i, part in enumerate(parts):
                owner = ".".join(parts[:i])
                if _is_private(part) and not _inside(importer_pkg, owner):
                    private.append(PrivateImport(module, owner, part, kind, line))
    return ImportScan(files=files, edges=tuple(edges), private=tuple(private))


def cycles(adj: Mapping[str, set[str]]) -> list[frozenset[str]]:
    """Strongly connected components that contain a cycle (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[frozenset[str]] = []
    counter = 0
    for root in sorted(adj):
        if root in index:
            continue
        work = [(root, iter(sorted(adj[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(adj.get(child, ())))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[node])
            if low[node] == index[node]:
                component = set()
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.add(member)
                    if member == node:
                        break
                if len(component) > 1 or node in adj.get(node, ()):
                    found.append(frozenset(component))
    return found


def _describe(scan: ImportScan, component: frozenset[str], kinds: set[str]) -> str:
    lines = [" <-> ".join(sorted(component))]
    for e in scan.edges:
        if e.kind in kinds and e.source in component and e.target in component:
            lines.append(f"    {e.source} -> {e.target} ({e.kind} import, line {e.line})")
    return "\n".join(lines)


def _file(scan: ImportScan, module: str) -> str:
    return scan.files[module].relative_to(REPO_DIR).as_posix()


# --------------------------------------------------------------------------------------------
# the package
# --------------------------------------------------------------------------------------------
def test_no_module_level_import_cycles() -> None:
    scan = scan_imports()
    found = set(cycles(scan.graph({"module"})))
    new = found - KNOWN_MODULE_CYCLES
    assert not new, "import cycles at module level:\n" + "\n".join(
        _describe(scan, c, {"module"}) for c in sorted(new, key=sorted)
    )
    stale = KNOWN_MODULE_CYCLES - found
    assert not stale, f"fixed cycles still listed in KNOWN_MODULE_CYCLES: {stale}"


def test_field_package_has_no_import_cycles_at_all() -> None:
    scan = scan_imports()
    kinds = {"module", "function", "typing"}
    found = cycles(scan.graph(kinds, within=f"{PACKAGE}.field"))
    assert not found, "import cycles inside magheading.field (any kind of import):\n" + "\n".join(
        _describe(scan, c, kinds) for c in found
    )


def test_no_new_private_imports_across_modules() -> None:
    scan = scan_imports()
    found: dict[tuple[str, str], PrivateImport] = {
        (_file(scan, p.source), p.name): p for p in scan.private
    }
    new = sorted(set(found) - KNOWN_PRIVATE_IMPORTS)
    assert not new, "private names imported from another module (make them public):\n" + "\n".join(
        f"    {f}:{found[(f, n)].line}: {n} from {found[(f, n)].origin} ({found[(f, n)].kind})"
        for f, n in new
    )
    stale = sorted(KNOWN_PRIVATE_IMPORTS - set(found))
    assert not stale, f"remove these fixed entries from KNOWN_PRIVATE_IMPORTS: {stale}"


def test_anomaly_layers_import_one_way() -> None:
    """anomaly_grid <- anomaly_io <- anomaly (the public entry point)."""
    scan = scan_imports()
    field = f"{PACKAGE}.field"
    edges = {(e.source, e.target) for e in scan.edges}
    assert (f"{field}.anomaly_io", f"{field}.anomaly_grid") in edges
    assert (f"{field}.anomaly", f"{field}.anomaly_io") in edges
    for low, high in [("anomaly_grid", "anomaly_io"), ("anomaly_grid", "anomaly"),
                      ("anomaly_io", "anomaly")]:
        assert (f"{field}.{low}", f"{field}.{high}") not in edges, (low, high)


def test_anomaly_public_names_still_importable() -> None:
    from magheading.field import anomaly, anomaly_grid, anomaly_io

    for name in anomaly.__all__:
        assert hasattr(anomaly, name), name
    assert anomaly.read_grid is anomaly_io.read_grid
    assert anomaly.write_grid is anomaly_io.write_grid
    assert anomaly.AnomalyGrid is anomaly_grid.AnomalyGrid
    assert issubclass(anomaly.AnomalyFileNotFoundError, anomaly.AnomalyMapError)


# --------------------------------------------------------------------------------------------
# the checker itself, on a throw-away package
# --------------------------------------------------------------------------------------------
def _write_package(root: Path, files: Mapping[str, str]) -> Path:
    for rel, text in files.items():
        path = root / "pkg" / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")
    return root / "pkg"


def test_checker_sees_every_kind_of_import(tmp_path: Path) -> None:
    pkg = _write_package(tmp_path, {
        "__init__.py": "",
        "a.py": "from .sub.b import thing\n",
        "sub/__init__.py": "from . import _impl\n",
        "sub/_impl.py": "",
        "sub/b.py": (
            "from typing import TYPE_CHECKING\n"
            "if TYPE_CHECKING:\n    from ..c import C\n"
            "def f():\n    from ..a import _hidden\n    import pkg.c\n"
        ),
        "c.py": "from pkg.sub._impl import x\nclass K:\n    from . import a\n",
    })
    scan = scan_imports(pkg, "pkg")
    got = {(e.source, e.target, e.kind) for e in scan.edges}
    assert got == {
        ("pkg.a", "pkg.sub.b", "module"),
        ("pkg.sub", "pkg.sub._impl", "module"),
        ("pkg.sub.b", "pkg.c", "typing"),
        ("pkg.sub.b", "pkg.a", "function"),
        ("pkg.sub.b", "pkg.c", "function"),
        ("pkg.c", "pkg.sub._impl", "module"),
        ("pkg.c", "pkg.a", "module"),
    }
    assert {(p.source, p.name) for p in scan.private} == {
        ("pkg.sub.b", "_hidden"),  # private name from another module, inside a function
        ("pkg.c", "_impl"),  # private module used from outside its package
    }
    # a -> sub.b -> a only through a function-level import: not a module-level cycle
    assert cycles(scan.graph({"module"})) == []
    assert frozenset({"pkg.a", "pkg.sub.b", "pkg.c"}) in cycles(
        scan.graph({"module", "function"})
    )


def test_checker_finds_a_module_level_cycle(tmp_path: Path) -> None:
    pkg = _write_package(tmp_path, {
        "__init__.py": "",
        "x.py": "import pkg.y\n",
        "y.py": "try:\n    from .x import X\nexcept ImportError:\n    pass\n",
        "z.py": "from . import z\n",
    })
    found = cycles(scan_imports(pkg, "pkg").graph({"module"}))
    assert sorted(found, key=sorted) == [frozenset({"pkg.x", "pkg.y"}), frozenset({"pkg.z"})]


def test_package_has_no_import_cycles_even_through_functions() -> None:
    """The estimation refactoring removed the last cycle closed by a function-level import
    (detectors ↔ switching); keep the whole package acyclic at run time."""
    scan = scan_imports()
    kinds = {"module", "function"}
    found = cycles(scan.graph(kinds))
    assert not found, "import cycles (module or function imports):\n" + "\n".join(
        _describe(scan, c, kinds) for c in found
    )
