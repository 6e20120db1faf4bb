"""The layout of the package: folders in a one-way layer order, no import cycle between modules,
no module longer than MAX_LINES, no function longer than MAX_FUNCTION_LINES.

Every import counts, wherever it stands (module level, inside a function, under ``if TYPE_CHECKING:``):
a lazy import still means one module knows the other."""

from __future__ import annotations

import ast
import pathlib
import re

import jaxctcr

PACKAGE = pathlib.Path(jaxctcr.__file__).resolve().parent
ROOT = PACKAGE.parent
#: The folders of ``jaxctcr/``, lowest first: a module imports only from its own folder and the folders
#: before it. ``__init__`` is the public namespace on top of everything.
LAYERS = ("_runtime", "_plot", "_core", "_examples", "_charfun", "_certify", "_roots", "_ctcr", "_maps",
          "_sim", "_schedule", "_identify", "hw", "__init__", "cli")
MAX_LINES = 800
MAX_FUNCTION_LINES = 120


def _module_name(path: pathlib.Path) -> tuple[list[str], bool]:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    is_pkg = parts[-1] == "__init__"
    return (parts[:-1] if is_pkg else parts), is_pkg


def _imports(path: pathlib.Path) -> set[str]:
    """The dotted jaxctcr modules (or names in them) that ``path`` imports anywhere in its body."""
    parts, is_pkg = _module_name(path)
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = parts if is_pkg else parts[:-1]
                base = base[: len(base) - (node.level - 1)]
                if node.module:
                    out.add(".".join(base + node.module.split(".")))
                else:
                    out |= {".".join(base + [a.name]) for a in node.names}
            elif node.module and node.module.split(".")[0] == "jaxctcr":
                out.add(node.module)
                out |= {f"{node.module}.{a.name}" for a in node.names}
        elif isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.split(".")[0] == "jaxctcr"}
    return out


def _modules() -> dict[str, pathlib.Path]:
    return {".".join(_module_name(p)[0]): p for p in PACKAGE.rglob("*.py")}


def import_graph() -> dict[str, set[str]]:
    """{module: the package modules it imports} (``from pkg import name`` counts ``pkg.name`` where
    that is a module, else ``pkg``)."""
    mods = _modules()
    graph = {}
    for name, path in mods.items():
        deps = set()
        for target in _imports(path):
            while target and target not in mods:
                target = target.rpartition(".")[0]
            if target and target != name:
                deps.add(target)
        graph[name] = deps
    return graph


def _layer(module: str) -> str:
    parts = module.split(".")
    return "__init__" if len(parts) == 1 else parts[1]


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


def _package_inits(graph):
    """A package's ``__init__`` that only re-exports from its own folder does not make a cycle with it."""
    return {m for m in graph if _modules()[m].name == "__init__.py" and m != "jaxctcr"}


def test_every_folder_is_a_layer():
    folders = {p.name for p in PACKAGE.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    loose = {p.stem for p in PACKAGE.glob("*.py")} - {"__init__"}
    assert folders <= set(LAYERS), f"folders without a place in LAYERS: {folders - set(LAYERS)}"
    assert not loose, f"modules outside every folder: {loose}"


def test_layers_import_only_downwards():
    bad = []
    for mod, deps in import_graph().items():
        for d in deps:
            if LAYERS.index(_layer(d)) > LAYERS.index(_layer(mod)):
                bad.append((mod, d))
    assert not bad, f"imports against the layer order {LAYERS}: {sorted(bad)}"


def test_layer_check_sees_a_violation():
    assert LAYERS.index(_layer("jaxctcr._ctcr.curves")) > LAYERS.index(_layer("jaxctcr._core.system"))
    g = import_graph()
    assert "jaxctcr._core.system" in g["jaxctcr._ctcr.curves"] | {d for m in g["jaxctcr._ctcr.curves"] for d in g[m]}


def test_no_import_cycle():
    g = import_graph()
    inits = _package_inits(g)
    g = {m: {d for d in deps if d not in inits} for m, deps in g.items()}
    assert find_cycles(g) == []


def test_cycle_finder_finds_a_cycle():
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_module_is_too_long():
    files = list(PACKAGE.rglob("*.py")) + list((ROOT / "hw").glob("*.py"))
    long = {str(p.relative_to(ROOT)): n for p in files
            if (n := len(p.read_text(encoding="utf-8").splitlines())) > MAX_LINES}
    assert not long, f"modules over {MAX_LINES} lines: {long}"


def test_no_function_is_too_long():
    out = {}
    for path in list(PACKAGE.rglob("*.py")) + list((ROOT / "hw").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                out[f"{path.relative_to(ROOT)}:{node.name}:{node.lineno}"] = node.end_lineno - node.lineno + 1
    assert len(out) > 500                             # it saw the package and the rig side
    long = {k: v for k, v in out.items() if v > MAX_FUNCTION_LINES}
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines (stage them): {long}"


def test_every_folder_says_what_it_is():
    """The README's tree is drawn from these docstrings (``python -m jaxctcr._layout``-free: a test
    compares the two)."""
    for layer in LAYERS[:-1]:
        init = PACKAGE / layer / "__init__.py"
        if init.exists():
            assert ast.get_docstring(ast.parse(init.read_text(encoding="utf-8"))), f"{layer}/__init__.py has no docstring"


# --- the README's tree, drawn from the packages' own docstrings ---------------------------------

TREE_START, TREE_END = "<!-- layout: generated by `python tests/test_layout.py` -->", "<!-- end of layout -->"


def _summary(path: pathlib.Path, width: int = 96) -> str:
    doc = ast.get_docstring(ast.parse(path.read_text(encoding="utf-8"))) or ""
    first = " ".join(doc.split("\n\n")[0].split())
    end = re.search(r"(?<!\beq)(?<!\beqs)(?<!\bFig)(?<!\bFigs)(?<!e\.g)(?<!i\.e)\.\s(?=[A-Z])", first)
    first = first if end is None else first[: end.start() + 1]
    return first if len(first) <= width else first[: width - 3].rsplit(" ", 1)[0] + " ..."


def tree() -> str:
    """The package tree in layer order: each folder with its docstring's first sentence, then its modules."""
    lines = ["jaxctcr/", f"  __init__.py  {_summary(PACKAGE / '__init__.py')}"]
    for layer in LAYERS[:-1] if LAYERS[-1] != "cli" else LAYERS:
        folder = PACKAGE / layer
        if not (folder / "__init__.py").exists():
            continue
        lines.append(f"  {layer}/  {_summary(folder / '__init__.py')}")
        for mod in sorted(folder.rglob("*.py")):
            if mod.name == "__init__.py" and mod.parent == folder:
                continue
            name = str(mod.relative_to(folder))
            lines.append(f"    {name}  {_summary(mod)}")
    return "\n".join(lines)


def _readme_block() -> str:
    return f"{TREE_START}\n```\n{tree()}\n```\n{TREE_END}"


def test_readme_tree_is_the_packages_own():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert TREE_START in readme and TREE_END in readme, "README.md lacks the generated layout block"
    start, end = readme.index(TREE_START), readme.index(TREE_END) + len(TREE_END)
    assert readme[start:end] == _readme_block(), "README's tree is stale: run `python tests/test_layout.py`"


if __name__ == "__main__":                     # rewrite the README's tree from the docstrings
    path = ROOT / "README.md"
    text = path.read_text(encoding="utf-8")
    start, end = text.index(TREE_START), text.index(TREE_END) + len(TREE_END)
    path.write_text(text[:start] + _readme_block() + text[end:], encoding="utf-8")
