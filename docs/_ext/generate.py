"""The pages made from the code at build time (never committed; see .gitignore).

* ``docs/api/``: one page per name in ``jaxctcr.__all__`` and an index grouping them by kind.
* ``docs/notebooks/``: the notebooks of ``notebooks/``, copied with one hidden set-up cell (figures
  inline; a cell that ends in ``.plot()`` shows the figure, not the dict of handles it returns).
  The copies stay output-free; myst-nb executes them through jupyter-cache.

Only public names are referenced: ``jaxctcr.<name>`` for every name in ``jaxctcr.__all__``.
"""

from __future__ import annotations

import inspect
import pathlib
import re

KINDS = (
    ("functions", "Functions"),
    ("classes", "Systems and results"),
    ("exceptions", "Errors and warnings"),
    ("data", "Constants"),
)

#: the hidden first cell of every executed notebook copy
SETUP_CELL = '''\
%matplotlib inline
from IPython import get_ipython as _get_ipython
from IPython.display import display as _display
from IPython.lib.pretty import pretty as _pretty


def _holds_artists(value):
    import matplotlib.artist
    if isinstance(value, matplotlib.artist.Artist):
        return True
    if isinstance(value, dict):
        return any(_holds_artists(v) for v in value.values())
    if isinstance(value, (list, tuple)):
        return any(_holds_artists(v) for v in value)
    return False


def _show_dict(value):
    # a dict of plot handles (what every .plot() returns) shows as its figure alone
    if not _holds_artists(value):
        _display({"text/plain": _pretty(value)}, raw=True)


_get_ipython().display_formatter.ipython_display_formatter.for_type(dict, _show_dict)
'''


def kind_of(obj) -> str:
    if inspect.isclass(obj):
        return "exceptions" if issubclass(obj, BaseException) else "classes"
    if callable(obj):
        return "functions"
    return "data"


def first_line(obj) -> str:
    doc = inspect.getdoc(obj) or ""
    line = doc.strip().split("\n\n")[0].replace("\n", " ").strip()
    return line


def _write(path: pathlib.Path, text: str) -> None:
    """Write only when the text changed (Sphinx rereads what is newer)."""
    if not path.exists() or path.read_text() != text:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def api_pages(docs: pathlib.Path) -> list[str]:
    import jaxctcr

    out = docs / "api"
    out.mkdir(exist_ok=True)
    names = list(jaxctcr.__all__)
    groups = {k: [] for k, _ in KINDS}
    for name in names:
        obj = getattr(jaxctcr, name)
        kind = kind_of(obj)
        groups[kind].append(name)
        directive = {"functions": "autofunction", "classes": "autoclass",
                     "exceptions": "autoexception", "data": "autodata"}[kind]
        title = f"jaxctcr.{name}"
        if kind == "data":
            body = [f".. py:data:: {name}", f"   :value: {_value(obj)}", ""]
            body += ["   " + ln for ln in doc_comment(name, docs.parent)] + [""]
        else:
            body = [f".. {directive}:: {name}"]
            body += ["   :show-inheritance:", ""] if kind == "exceptions" else [""]
        _write(out / f"{name}.rst", "\n".join([
            title, "=" * len(title), "",
            ".. currentmodule:: jaxctcr", "",
            *body,
        ]))
    for stale in out.glob("*.rst"):
        if stale.stem not in names and stale.stem != "index":
            stale.unlink()
    lines = ["API reference", "=============", "",
             "Every public name of the package, ``jaxctcr.<name>`` (the names in ``jaxctcr.__all__``;",
             "``import jaxctcr`` is lazy, each name loads its module on first use). All delays are in seconds.",
             ""]
    for kind, heading in KINDS:
        if not groups[kind]:
            continue
        lines += [heading, "-" * len(heading), "", ".. list-table::", "   :widths: 30 70", ""]
        for name in groups[kind]:
            summary = (" ".join(doc_comment(name, docs.parent)) if kind == "data"
                       else first_line(getattr(jaxctcr, name)))
            lines += [f"   * - :doc:`{name} <{name}>`", f"     - {_escape(summary)}"]
        lines += ["", ".. toctree::", "   :hidden:", ""] + [f"   {n}" for n in groups[kind]] + [""]
    _write(out / "index.rst", "\n".join(lines))
    return names


def _value(obj) -> str:
    import numpy as np

    if isinstance(obj, np.ndarray):
        return "numpy.array(" + repr(obj.tolist()) + ")"
    return repr(obj).replace("\n", " ")


def doc_comment(name: str, root: pathlib.Path) -> list[str]:
    """The ``#:`` comment above ``NAME = ...`` (or above the run of constants it opens) in the
    package's sources."""
    for path in sorted((root / "jaxctcr").rglob("*.py")):
        lines = path.read_text().splitlines()
        for i, line in enumerate(lines):
            if re.match(rf"{re.escape(name)}\s*(:[^=]*)?=", line):
                found, j = [], i - 1
                while j >= 0 and re.match(r"[A-Z][A-Z0-9_]*\s*(:[^=]*)?=", lines[j]):
                    j -= 1                    # one comment above a run of constants covers them all
                while j >= 0 and lines[j].lstrip().startswith("#:"):
                    found.insert(0, lines[j].lstrip()[2:].strip())
                    j -= 1
                if found:
                    return found
    return []


def _escape(text: str) -> str:
    """A docstring's first sentence as plain text in a table cell."""
    for ch in "\\*|_":
        text = text.replace(ch, "\\" + ch)
    return text.replace("`", "")


def notebook_copies(docs: pathlib.Path, root: pathlib.Path) -> list[str]:
    import nbformat

    out = docs / "notebooks"
    out.mkdir(exist_ok=True)
    names = []
    for src in sorted((root / "notebooks").glob("*.ipynb")):
        nb = nbformat.read(src, as_version=4)
        for cell in nb.cells:
            if cell.cell_type == "code" and cell.get("outputs"):
                raise RuntimeError(f"{src}: outputs must not be committed (the site executes it)")
        setup = nbformat.v4.new_code_cell(SETUP_CELL)
        setup.metadata["tags"] = ["remove-cell"]
        nb.cells.insert(0, setup)
        _write(out / src.name, nbformat.writes(nb))
        names.append(src.stem)
    for stale in out.glob("*.ipynb"):
        if stale.stem not in names:
            stale.unlink()
    return names


def all_pages(docs: pathlib.Path, root: pathlib.Path) -> None:
    api_pages(docs)
    notebook_copies(docs, root)
