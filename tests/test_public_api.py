"""The public API is annotated ("type hints on the public API"): every argument of every
public function (``jaxctcr.__all__``) and its return value carry a type hint, so an IDE or a type
checker sees what each call takes. Checked on the undecorated functions' signatures (annotation
strings: the names they use are imported for type checking only)."""

from __future__ import annotations

import inspect

import jaxctcr


def _public_functions():
    for name in jaxctcr.__all__:
        obj = getattr(jaxctcr, name)
        if inspect.isclass(obj) or not callable(obj):
            continue
        yield name, inspect.unwrap(obj)


def test_public_functions_are_annotated():
    seen, missing = 0, {}
    for name, fn in _public_functions():
        sig = inspect.signature(fn)
        seen += 1
        bare = [p.name for p in sig.parameters.values()
                if p.annotation is inspect.Parameter.empty and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]
        if sig.return_annotation is inspect.Signature.empty:
            bare.append("return")
        if bare:
            missing[name] = bare
    assert seen >= 25                      # it saw the public functions (not only the classes)
    assert not missing, f"public functions without type hints: {missing}"
