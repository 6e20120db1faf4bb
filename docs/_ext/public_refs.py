"""Cross-references to where a public name is defined resolve to its public page.

Type hints and docstrings name a class by its defining module (``jaxctcr._roots.RightmostRoots``);
the site documents it once, as ``jaxctcr.RightmostRoots``. A reference whose last component is a
name in ``jaxctcr.__all__`` is sent there. Names of the standard library, numpy, JAX and matplotlib
are not documented here (the build reaches no other site), so references to them are not checked;
nor are references to names of jaxctcr that exist but have no page by design (private modules,
the advanced names outside ``__all__``, a constant of the defining module), nor "targets" that are
not Python names at all. A reference to a name that does not exist warns.
"""

from __future__ import annotations

import builtins
import re

EXTERNAL = re.compile(r"^(numpy|np|jax|jaxlib|matplotlib|h5py|scipy|argparse|collections|typing|"
                      r"dataclasses|pathlib|os|io|enum|abc|concurrent|threading|types|_io)(\.|$)")


def _resolve(app, env, node, contnode):
    import jaxctcr

    if node.get("refdomain") != "py":
        return None
    target = node.get("reftarget", "")
    last = target.rsplit(".", 1)[-1]
    if target.startswith("jaxctcr.") and last in jaxctcr.__all__ and target != f"jaxctcr.{last}":
        domain = env.get_domain("py")
        return domain.resolve_xref(env, node["refdoc"], app.builder, node["reftype"], f"jaxctcr.{last}",
                                   node, contnode)
    return None


def exists(target: str) -> bool:
    """``target`` names a module or an attribute that exists (a private name of jaxctcr: no page)."""
    import importlib
    import importlib.util

    parts = target.split(".")
    for cut in range(len(parts), 0, -1):
        module = ".".join(parts[:cut])
        try:
            if importlib.util.find_spec(module) is None:
                continue
            obj = importlib.import_module(module)
        except (ImportError, ValueError):
            continue
        try:
            for attr in parts[cut:]:
                obj = getattr(obj, attr)
        except AttributeError:
            return False
        return True
    return False


def _ignored(app, env, node, contnode):
    """External names, and jaxctcr's private names that exist: render as text, unchecked.
    A reference to a name that does not exist still warns."""
    if node.get("refdomain") != "py":
        return None
    target = node.get("reftarget", "")
    if EXTERNAL.match(target) or target in dir(builtins) or target in ("ArrayLike", "NDArray", "Self"):
        return contnode
    if not re.fullmatch(r"[A-Za-z_][\w.]*", target):
        return contnode               # not a Python name (napoleon's reading of a prose line as a type)
    if target.startswith("jaxctcr.") and target.split(".", 1)[1] not in jaxctcr_all() and exists(target):
        return contnode
    # a name of the module that defines the documented object (``:data:`ORDER_LADDER```)
    owner = _documented_object(node.get("refdoc", ""))
    module = getattr(owner, "__module__", None) or ""
    if module.startswith("jaxctcr") and "." not in target and exists(f"{module}.{target}"):
        return contnode
    return None


def jaxctcr_all():
    import jaxctcr

    return set(jaxctcr.__all__)


def _documented_object(docname: str):
    """The public object an API page (``api/NAME``) documents, or None."""
    import jaxctcr

    if not docname.startswith("api/"):
        return None
    name = docname.split("/", 1)[1]
    return getattr(jaxctcr, name, None) if name in jaxctcr.__all__ else None


def setup(app):
    app.connect("missing-reference", _resolve, priority=400)
    app.connect("missing-reference", _ignored, priority=600)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
