"""The configuration table (jaxctcr._runtime.config) is the whole environment surface: every
``JAXCTCR_*`` name the package, the rig side or a notebook mentions is in it, and the README shows it."""

import pathlib
import re

import pytest

from jaxctcr._runtime import config

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _mentioned():
    names = set()
    for folder, pattern in (("jaxctcr", "*.py"), ("hw", "*.py"), ("notebooks", "*.ipynb")):
        for path in (ROOT / folder).rglob(pattern):
            names |= set(re.findall(r"JAXCTCR_[A-Z0-9_]*[A-Z0-9]", path.read_text(encoding="utf-8")))
    return names


def test_every_variable_mentioned_is_in_the_table():
    assert _mentioned() - config.NAMES == set()
    assert len(config.NAMES) == len(config.VARIABLES) >= 9


def test_every_variable_is_read_somewhere_or_documented_as_the_notebooks():
    mentioned = _mentioned()
    assert config.NAMES - mentioned == set()


def test_readme_shows_the_table():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert config.table_markdown() in readme


def test_read_refuses_a_name_outside_the_table(monkeypatch):
    monkeypatch.setenv("JAXCTCR_MAX_POINTS", "5")
    assert config.read("JAXCTCR_MAX_POINTS") == "5"
    assert config.read("JAXCTCR_MAX_POINTS", {}) is None
    with pytest.raises(KeyError, match="not a jaxctcr configuration variable"):
        config.read("JAXCTCR_NO_SUCH_THING")
