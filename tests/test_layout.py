"""The layout of the package (issue 15): no import cycle between the modules of ``jaxctcr/`` at
module level, and no module longer than MAX_LINES.

Module-level imports are those outside any function or class body and outside ``if TYPE_CHECKING:``
blocks (annotation-only imports never run). A function-level import that closes a cycle is reported
by :func:`import_graph` with ``function_level=True`` but is not asserted here (some are deliberate:
lazy imports of matplotlib-backed plotting or of the CLI's heavy parts)."""

from __future__ import annotations

import ast
import pathlib

PACKAGE = pathlib.Path(__file__).resolve().parent.parent / "jaxctcr"
#: The longest module may have this many lines. After the split of _crossing.py (1672 lines) the longest
#: is cli.py (1021, the next candidate for a split); the bound leaves room for additions there, not for
#: another 1600-line module.
MAX_LINES = 1200
#: Cycles that exist only through function-level imports (each such import runs after both modules are
#: loaded, so it works, but the two modules know each other). Known ones, to be removed, not added to.
KNOWN_FUNCTION_LEVEL_CYCLES: list = []          # none left (the last two went in session 4: _walk, _describe)


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _targets(node: ast.ImportFrom | ast.Import, modules: set[str]) -> set[str]:
    """The package modules an import statement imports."""
    out = set()
    if isinstance(node, ast.Import):
        for a in node.names:
            parts = a.name.split(".")
            if parts[0] == "jaxctcr" and len(parts) > 1 and parts[1] in modules:
                out.add(parts[1])
        return out
    if node.level == 1 or (node.level == 0 and (node.module or "").split(".")[0] == "jaxctcr"):
        mod = (node.module or "") if node.level == 1 else ".".join((node.module or "").split(".")[1:])
        if mod:
            head = mod.split(".")[0]
            if head in modules:
                out.add(head)
        else:                                             # from . import a, b
            out |= {a.name for a in node.names if a.name in modules}
    return out


def _walk(body, function_level: bool, in_function: bool = False):
    for node in body:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            if function_level or not in_function:
                yield node
        elif isinstance(node, ast.If) and _is_type_checking(node.test):
            continue
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            inner = in_function or not isinstance(node, ast.ClassDef)
            if function_level or not inner:
                yield from _walk(node.body, function_level, inner)
        else:
            for field in ("body", "orelse", "finalbody", "handlers"):
                sub = getattr(node, field, None)
                if isinstance(sub, list):
                    yield from _walk(sub, function_level, in_function)


def import_graph(function_level: bool = False) -> dict[str, set[str]]:
    """{module: the package modules it imports} for every ``jaxctcr/*.py``."""
    files = {p.stem: p for p in PACKAGE.glob("*.py")}
    modules = set(files)
    graph = {}
    for name, path in files.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        deps = set()
        for node in _walk(tree.body, function_level):
            deps |= _targets(node, modules)
        deps.discard(name)
        graph[name] = deps
    return graph


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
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

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_graph_sees_the_crossing_pieces():
    g = import_graph()
    assert {"_cross_kernels", "_cross_problem", "_cross_offspring"} <= g["_crossing"] | {
        d for m in g["_crossing"] for d in g[m]}
    assert "_crossing" in g["_regions"]
    assert "_cross_problem" not in g["_cross_kernels"]          # kernels sit below the problem


def test_no_module_level_import_cycle():
    assert find_cycles(import_graph()) == []


def test_no_new_function_level_cycle():
    new = [c for c in find_cycles(import_graph(function_level=True))
           if not any(set(c) <= set(k) for k in KNOWN_FUNCTION_LEVEL_CYCLES)]
    assert new == [], f"import cycles through function-level imports: {new}"


def test_cycle_finder_finds_a_cycle():
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_module_is_too_long():
    lengths = {p.name: len(p.read_text(encoding="utf-8").splitlines()) for p in PACKAGE.glob("*.py")}
    long = {k: v for k, v in lengths.items() if v > MAX_LINES}
    assert not long, f"modules over {MAX_LINES} lines: {long}"


#: The longest function (or method) of jaxctcr/ and hw/ may have this many lines, docstring included.
#: Session 5 staged the drivers that had grown past it: _roots.rightmost_roots 207 -> 46 (_RootsRun),
#: _schedule.schedule 165 -> 98, _simulate.simulate 158 -> 93, hw/_audit.check_log 177 -> 31; the
#: longest is then _regions.stability_map (112, half of it the docstring).
MAX_FUNCTION_LINES = 120


def _function_lengths():
    root = PACKAGE.parent
    out = {}
    for path in list(PACKAGE.glob("*.py")) + list((root / "hw").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                out[f"{path.relative_to(root)}:{node.name}:{node.lineno}"] = node.end_lineno - node.lineno + 1
    return out


def test_no_function_is_too_long():
    lengths = _function_lengths()
    assert len(lengths) > 500                             # it saw the package and the rig side
    long = {k: v for k, v in lengths.items() if v > MAX_FUNCTION_LINES}
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines (stage them): {long}"
