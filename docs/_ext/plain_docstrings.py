"""Docstrings that are not valid reStructuredText are shown as the plain text they are.

jaxctcr's docstrings are written for ``help()``: aligned argument lists, ``|CE|`` for a modulus,
``[a, b)`` intervals. Parsed as reStructuredText some of them are malformed (a ``|x|`` is a
substitution, an aligned continuation an unexpected indentation). Such a docstring is shown
verbatim, as ``help()`` shows it, instead of mangled; every one that falls back is logged (an
info line, not a warning), and ``-D jaxctcr_plain_docstrings=0`` renders them all as
reStructuredText so that their warnings can be seen and fixed.

A base of a public class that is private (``jaxctcr._x.Y`` not in ``jaxctcr.__all__``, no page) is
replaced in "Bases:" by its own bases.
"""

from __future__ import annotations

import io
import re

from docutils.core import publish_doctree
from sphinx.util import logging

logger = logging.getLogger(__name__)

_ROLE = re.compile(r":(?:[a-z]+:)?[a-z]+:`([^`]*)`")
FALLBACKS: list[str] = []


def _napoleon_config():
    from sphinx.ext.napoleon import Config

    return Config(napoleon_google_docstring=True, napoleon_numpy_docstring=False,
                  napoleon_use_ivar=True)


NAPOLEON = _napoleon_config()


def is_clean_rst(text: str) -> bool:
    """True when docutils parses ``text`` without a warning (Sphinx roles taken as literals)."""
    probe = _ROLE.sub(lambda m: "``" + m.group(1).replace("`", "") + "``", text)
    stream = io.StringIO()
    try:
        publish_doctree(probe, settings_overrides={
            "report_level": 2, "halt_level": 5, "warning_stream": stream, "file_insertion_enabled": False,
            "raw_enabled": False})
    except Exception:          # SystemMessage, or a Sphinx directive that needs a build: not plain RST
        return False
    return not stream.getvalue().strip()


def _process(app, what, name, obj, options, lines):
    if not app.config.jaxctcr_plain_docstrings or not lines:
        return
    import inspect

    raw = inspect.getdoc(obj) if what not in ("attribute", "data", "property") else None
    text = raw if raw else "\n".join(lines)
    if what in ("function", "method", "class", "exception"):
        # "Arguments:" / "Returns:" sections (napoleon's Google style); attribute and property
        # docstrings are left alone: napoleon would take "Re(s) (1/s): ..." for a type
        from sphinx.ext.napoleon.docstring import GoogleDocstring

        converted = GoogleDocstring(list(lines), NAPOLEON, app, what, name, obj, options).lines()
    else:
        converted = list(lines)
    if is_clean_rst("\n".join(converted)):
        lines[:] = converted
        return
    FALLBACKS.append(name)
    logger.info(f"plain-text docstring (not valid reStructuredText): {name}")
    lines[:] = ["::", ""] + ["    " + ln if ln.strip() else "" for ln in text.splitlines()] + [""]


def public_bases(bases) -> list:
    """``bases`` with each private jaxctcr class (no page) replaced by its own bases, recursively."""
    import jaxctcr

    out = []
    for b in bases:
        private = getattr(b, "__module__", "").startswith("jaxctcr._") and b.__name__ not in jaxctcr.__all__
        for c in (public_bases(b.__bases__) if private else [b]):
            if c not in out:
                out.append(c)
    return out


def _bases(app, name, obj, options, bases):
    bases[:] = public_bases(bases) or [object]


def setup(app):
    app.add_config_value("jaxctcr_plain_docstrings", True, "env", types=(bool, int))
    app.connect("autodoc-process-docstring", _process, priority=900)
    app.connect("autodoc-process-bases", _bases)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
