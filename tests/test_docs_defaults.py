"""The defaults the docstrings and ``--help`` state are the code's.

The convention: an argument's entry ends with ``(default VALUE)`` or ``(default VALUE: what it
means)``, VALUE as in the signature (``None`` / ``"auto"`` when the default is computed, the colon
then says what it is); a computed default that is a module constant reads ``:data:`NAME` = VALUE``.
This test parses every public function's and method's docstring and checks each ``(default VALUE)``
against :func:`inspect.signature` and each ``:data:`NAME` = VALUE`` against the constant, and every
command-line flag's ``(default VALUE)`` against argparse's default. Descriptive values that are no
Python expression (``(default all)``, ``(default 2k + 10)``) are not checked.
"""

from __future__ import annotations

import argparse
import inspect
import math
import os
import re

import jaxctcr
import jaxctcr_rig
from jaxctcr import hw

_ENTRY = re.compile(r"^\s+([a-z_]\w*(?:,\s*[a-z_]\w*)*):\s")
_DEFAULT = re.compile(r"\(default:?\s+(\"[^\"]*\"|'[^']*'|\(\)|[^\s,;:)]+(?:\s+pi\b)?)")
_CONSTANT = re.compile(r":data:`~?(?:jaxctcr\.)?(\w+)` = (\{[^}]*\}|[^\s,;)]+(?:\s+pi\b)?)")
_SAFE = re.compile(r"^[\w.+\-*/ ()\"'{}:,]+$")


def _value(token):
    """The Python value of a documented default, or a sentinel when it is descriptive text."""
    expr = re.sub(r"(\d)\s+pi\b", r"\1*pi", token.strip())
    if not _SAFE.match(expr):
        return _TEXT
    try:
        return eval(expr, {"__builtins__": {}}, {"pi": math.pi, "True": True, "False": False, "None": None})
    except Exception:
        return _TEXT


_TEXT = object()


def _same(doc, code):
    if isinstance(code, (list, tuple)) and isinstance(doc, (list, tuple)):
        return len(doc) == len(code) and all(_same(a, b) for a, b in zip(doc, code))
    if isinstance(code, dict) and isinstance(doc, dict):
        return doc.keys() == code.keys() and all(_same(doc[k], code[k]) for k in doc)
    numbers = (int, float)
    if isinstance(doc, numbers) and isinstance(code, numbers) and not isinstance(doc, bool) \
            and not isinstance(code, bool):
        return math.isclose(doc, code, rel_tol=1e-12, abs_tol=0.0)
    return type(doc) is type(code) and doc == code


def _public_callables():
    seen, out = set(), []
    for mod, names in ((jaxctcr, jaxctcr.__all__), (hw, hw.__all__),
                       (jaxctcr_rig, [n for n in dir(jaxctcr_rig) if not n.startswith("_")])):
        for name in names:
            obj = getattr(mod, name)
            items = [(name, obj)] if inspect.isfunction(obj) else []
            if inspect.isclass(obj):
                items += [(f"{name}.{m}", f) for m, f in vars(obj).items()
                          if inspect.isfunction(f) and (not m.startswith("_") or m == "__init__")]
            for qual, f in items:
                if id(f) not in seen and (f.__module__ or "").startswith(("jaxctcr", "jaxctcr_rig")):
                    seen.add(id(f))
                    out.append((qual, f))
    return out


def _entries(doc, params):
    """{(names...): text} of the docstring's argument entries whose names are parameters."""
    out, cur = {}, None
    for line in doc.splitlines():
        m = _ENTRY.match(line)
        if m:
            names = tuple(n.strip() for n in m.group(1).split(","))
            if all(n in params for n in names):
                cur = names
                out[cur] = line[m.end():]
                continue
        if cur is not None and line.strip() and line.startswith(" " * 8):
            out[cur] += " " + line.strip()
        else:
            cur = None
    return out


def test_documented_argument_defaults_are_the_signatures():
    checked, wrong = 0, []
    for qual, f in _public_callables():
        params = inspect.signature(f).parameters
        for names, text in _entries(inspect.getdoc(f) or "", params).items():
            defaults = {params[n].default for n in names if params[n].default is not inspect.Parameter.empty}
            for token in _DEFAULT.findall(text):
                doc = _value(token)
                if doc is _TEXT:
                    continue
                if len(names) != 1 or params[names[0]].default is inspect.Parameter.empty:
                    wrong.append(f"{qual}({', '.join(names)}): documents (default {token}) but "
                                 f"{'has no default' if not defaults else 'names several arguments'}")
                    continue
                checked += 1
                code = params[names[0]].default
                if not _same(doc, code):
                    wrong.append(f"{qual}({names[0]}): docstring says default {token}, the code {code!r}")
    assert not wrong, "\n".join(wrong)
    assert checked >= 25, checked  # the walk found the entries (a docstring format change would hide them)


def test_documented_constants_are_the_code():
    checked, wrong = 0, []
    for qual, f in _public_callables() + [(n, getattr(jaxctcr, n)) for n in jaxctcr.__all__
                                          if inspect.isclass(getattr(jaxctcr, n))]:
        mod = inspect.getmodule(f)
        for name, token in _CONSTANT.findall(inspect.getdoc(f) or ""):
            code = getattr(mod, name, getattr(jaxctcr, name, _TEXT))
            doc = _value(token)
            assert code is not _TEXT and doc is not _TEXT, (qual, name, token)
            checked += 1
            if not _same(doc, code):
                wrong.append(f"{qual}: docstring says {name} = {token}, the code {code!r}")
    assert not wrong, "\n".join(wrong)
    assert checked >= 6, checked


def _flags(parser, path=()):
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for verb, sub in a.choices.items():
                yield from _flags(sub, path + (verb,))
        elif a.help:
            yield path, a


def test_documented_flag_defaults_are_argparses():
    from jaxctcr.cli import build_parser
    from jaxctcr_rig.rig import build_parser as rig_parser

    checked, wrong = 0, []
    for prog, parser in (("jaxctcr", build_parser()), ("python -m jaxctcr_rig.rig", rig_parser())):
        for path, action in _flags(parser):
            text = action.help.replace("%%", "%")
            for m in re.finditer(r"\(default\s+([^);]*)", text):
                if action.default is None:  # computed (an environment variable, the path): described
                    continue
                words = re.split(r"[,:]", m.group(1))[0].split()
                code = action.default
                if isinstance(code, (list, tuple)):
                    ok = _same([_value(w) for w in words[:len(code)]], list(code))
                elif isinstance(code, str):
                    ok = os.path.normpath(words[0]) == os.path.normpath(code)
                else:
                    ok = _same(_value(words[0]), code) or _same(float(_value(words[0])), float(code))
                checked += 1
                if not ok:
                    wrong.append(f"{prog} {' '.join(path)} {action.option_strings[0]}: help says "
                                 f"(default {m.group(1)}), argparse has {code!r}")
    assert not wrong, "\n".join(wrong)
    assert checked >= 15, checked
