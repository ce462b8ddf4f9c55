"""The package's shape: no module over 600 lines, no function over 80 (docstring included), no
import cycle among the modules' top-level imports, and strict layering of the subpackages and top
modules (no import, lazy ones included, from a lower one to a higher one)."""

from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"
MODULES = sorted((SRC / "nvsm").rglob("*.py"))
MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 80


def module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def test_no_module_over_600_lines():
    big = {str(p.relative_to(SRC)): n for p in MODULES if (n := p.read_text().count("\n")) > MAX_MODULE_LINES}
    assert big == {}


def test_no_function_over_80_lines():
    long = {}
    for p in MODULES:
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long[f"{p.relative_to(SRC)}:{node.name}"] = n
    assert long == {}


def import_graph() -> dict[str, set[str]]:
    """Module -> the nvsm modules its top-level imports name (``TYPE_CHECKING`` blocks left out)."""
    names = {module_name(p): p for p in MODULES}
    graph = {}
    for name, path in names.items():
        body = ast.parse(path.read_text()).body
        nodes = body + [
            n for b in body if isinstance(b, ast.If) and "TYPE_CHECKING" not in ast.unparse(b.test) for n in b.body
        ]
        edges = set()
        for n in nodes:
            if isinstance(n, ast.Import):
                edges.update(a.name for a in n.names if a.name in names)
            elif isinstance(n, ast.ImportFrom) and n.module and n.module.startswith("nvsm"):
                for a in n.names:
                    sub = f"{n.module}.{a.name}"
                    edges.add(sub if sub in names else n.module)
        graph[name] = {e for e in edges if e in names and e != name}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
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
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_the_cycle_check_finds_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycle():
    assert cycles(import_graph()) == []


def unit_of(module: str) -> str:
    """The layering unit of a module: its first-level subpackage or top module (``nvsm.data.kitti``
    -> ``data``, ``nvsm.train`` -> ``train``); the package's ``__init__`` is ``<root>``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "<root>"


def unit_graph() -> dict[str, set[str]]:
    """Unit -> the units it imports anything from: every import statement, at the top, inside a
    function (the lazy imports that keep ``nvsm --help`` torch-free) or under ``TYPE_CHECKING``."""
    names = {module_name(p) for p in MODULES}
    graph: dict[str, set[str]] = {unit_of(n): set() for n in names}
    for path in MODULES:
        unit = unit_of(module_name(path))
        for n in ast.walk(ast.parse(path.read_text())):
            if isinstance(n, ast.Import):
                targets = [a.name for a in n.names]
            elif isinstance(n, ast.ImportFrom) and n.module and n.level == 0:
                targets = [f"nvsm.{a.name}" for a in n.names] if n.module == "nvsm" else [n.module]
            else:
                continue
            graph[unit] |= {unit_of(t) for t in targets if t.split(".")[0] == "nvsm"} - {unit}
    return graph


def test_the_layering_check_finds_an_upward_import():
    assert unit_of("nvsm.data.kitti") == "data" and unit_of("nvsm") == "<root>"
    assert cycles({"io": set(), "data": {"io"}, "train": {"data"}}) == []
    assert cycles({"io": {"train"}, "data": {"io"}, "train": {"data"}}) == [["data", "io", "train"]]


def test_the_subpackages_and_modules_are_layered():
    """Strict layering: the units can be ordered so that every import, lazy ones included, goes to
    a unit lower down (a lower unit never imports a higher one, even inside a function)."""
    graph = unit_graph()
    assert {"io", "geometry", "render", "data", "model", "engine", "nvsm", "methods", "cli"} <= set(graph)
    assert cycles(graph) == []
    # the bottom layers import nothing of the package's
    assert graph["io"] == graph["settings"] == graph["version"] == set()


TESTS = Path(__file__).resolve().parent


def missing_test_files(modules: list[str], tests: set[str]) -> list[str]:
    """The modules (``nvsm.a.b`` names) without a test file by the mirroring rule of tests/README.md:
    ``nvsm.m`` -> ``test_m.py``; a subpackage ``nvsm.p`` and its modules -> ``test_p.py`` (or
    ``test_<module>.py`` of its own); ``nvsm.data.m`` -> ``data/test_m.py``. ``tests`` holds the
    test files' paths relative to tests/. The package's and ``nvsm.data``'s ``__init__`` and
    ``__main__`` modules are tested by tests/test_package.py."""
    out = []
    for m in modules:
        parts = m.split(".")[1:]
        if not parts or parts[-1] == "__main__" or parts == ["data"]:
            continue
        if parts[0] == "data":
            wanted = {f"data/test_{parts[1]}.py"}
        else:
            wanted = {f"test_{parts[0]}.py", f"test_{parts[-1]}.py"}
        if not wanted & tests:
            out.append(m)
    return out


def test_the_mirror_check_finds_a_module_without_tests():
    tests = {"test_geometry.py", "test_estep.py", "data/test_kitti.py", "test_train.py"}
    modules = ["nvsm", "nvsm.data", "nvsm.data.kitti", "nvsm.data.photos", "nvsm.geometry.poses", "nvsm.nvsm.estep"]
    assert missing_test_files([*modules, "nvsm.train", "nvsm.smoke"], tests) == ["nvsm.data.photos", "nvsm.smoke"]


def test_every_module_has_a_test_file():
    tests = {str(p.relative_to(TESTS)) for p in TESTS.rglob("test_*.py")}
    assert missing_test_files([module_name(p) for p in MODULES], tests) == []
