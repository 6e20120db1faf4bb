"""The documentation site covers the code: every public name, verb, variable, file field, diagnosis
and figure has its place, and the site's own tools (page generator, link check) work.

These checks need no Sphinx (`make test` does not install it); `make docs` builds the site itself
with warnings as errors and runs docs/check_links.py on it.
"""

import importlib
import json
import pathlib
import re
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
sys.path.insert(0, str(DOCS / "_ext"))
sys.path.insert(0, str(DOCS))

import jaxctcr  # noqa: E402


def page(name):
    return (DOCS / name).read_text()


def test_every_public_name_gets_an_api_page(tmp_path):
    generate = importlib.import_module("generate")
    (tmp_path / "jaxctcr").symlink_to(ROOT / "jaxctcr")
    docs = tmp_path / "docs"
    docs.mkdir()
    names = generate.api_pages(docs)
    assert sorted(names) == sorted(jaxctcr.__all__)
    index = (docs / "api" / "index.rst").read_text()
    for name in jaxctcr.__all__:
        text = (docs / "api" / f"{name}.rst").read_text()
        assert f":: {name}" in text, name                       # one directive documents it
        assert f"   {name}\n" in index, name                     # and the index's toctree holds it
    # a constant's page carries its value and the #: comment of its definition
    t2 = (docs / "api" / "T2.rst").read_text()
    assert ":value: (0.054, 0.048)" in t2 and "Test points" in t2


def test_a_stale_api_page_is_removed(tmp_path):
    generate = importlib.import_module("generate")
    (tmp_path / "jaxctcr").symlink_to(ROOT / "jaxctcr")
    docs = tmp_path / "docs"
    (docs / "api").mkdir(parents=True)
    (docs / "api" / "no_such_name.rst").write_text("x")
    generate.api_pages(docs)
    assert not (docs / "api" / "no_such_name.rst").exists()


def test_every_cli_verb_and_flag_is_in_the_reference():
    from jaxctcr.cli import build_parser

    cli_reference = importlib.import_module("cli_reference")
    parser = build_parser()
    text = "\n".join(cli_reference.reference_lines(parser))
    verbs = cli_reference.subcommands(parser)
    assert {"roots", "map", "curves", "schedule", "simulate", "push", "rig-status", "info"} <= set(verbs)
    for verb, sub in verbs.items():
        assert f"\njaxctcr {verb}\n" in text, verb
        for action in sub._actions:
            for flag in action.option_strings:
                if flag not in ("-h", "--help"):
                    assert flag in text, (verb, flag)
    assert ".. jaxctcr-cli::" in page("cli.md")


def test_every_environment_variable_is_in_the_configuration_table():
    used = set()
    for path in (ROOT / "jaxctcr").rglob("*.py"):
        used |= set(re.findall(r"JAXCTCR_[A-Z0-9_]+", path.read_text()))
    for path in (ROOT / "notebooks").glob("*.ipynb"):
        used |= set(re.findall(r"JAXCTCR_[A-Z0-9_]+", path.read_text()))
    assert {"JAXCTCR_CACHE_DIR", "JAXCTCR_MAX_MEMORY", "JAXCTCR_PRELOAD"} <= used
    rows = set(re.findall(r"^\| `(JAXCTCR_[A-Z0-9_]+)` \|", page("configuration.md"), re.M))
    assert used <= rows, f"undocumented: {sorted(used - rows)}"


def test_every_system_file_kind_is_documented():
    with pytest.raises(jaxctcr.SystemFileError) as err:
        jaxctcr.system_from_json({"kind": "no-such-kind"})
    kinds = re.findall(r"'([a-z][a-z-]+)'", str(err.value).split("must be", 1)[1])
    assert "state-space" in kinds and "quasi-polynomial" in kinds
    formats = page("formats.md")
    for kind in kinds:
        assert f"### `{kind}`" in formats, kind


@pytest.fixture(scope="module")
def written_files(tmp_path_factory):
    from jaxctcr.cli import main

    folder = tmp_path_factory.mktemp("files")
    out = folder / "map.h5"
    assert main(["map", "cart-pendulum", "--tau1", "0:0.18:3", "--tau2", "0:0.17:3", "--out", str(out)]) == 0
    sim = jaxctcr.simulate(jaxctcr.T2, duration=0.05)
    return out, pathlib.Path(sim.to_hdf5(folder / "sim.h5"))


def _names(path):
    import h5py

    datasets, attrs = set(), set()
    with h5py.File(path, "r") as fh:
        attrs |= set(fh.attrs)

        def visit(name, obj):
            base = name.rsplit("/", 1)[-1]
            if isinstance(obj, h5py.Dataset):
                datasets.add(base)
            for a in obj.attrs:
                if a not in ("DIMENSION_LIST", "REFERENCE_LIST", "CLASS", "NAME", "_Netcdf4Dimid"):
                    attrs.add(a)
        fh.visititems(visit)
        codes = json.loads(fh["unknown_reason"].attrs["codes"]) if "unknown_reason" in fh else {}
    return datasets, attrs, codes


def test_every_dataset_and_attribute_of_the_files_is_documented(written_files):
    formats = page("formats.md")
    documented = set(re.findall(r"`([A-Za-z_0-9]+)`", formats))
    for path in written_files:
        datasets, attrs, _ = _names(path)
        missing = {n for n in datasets | attrs
                   if n not in documented and not (n.startswith("method_") or re.fullmatch(r"curve_\d+", n))}
        assert not missing, f"{path.name}: undocumented {sorted(missing)}"


def test_every_diagnosis_code_is_explained(written_files):
    _, _, codes = _names(written_files[0])
    assert "missed-root" in codes and "not-verified" in codes
    rows = set(re.findall(r"^\| `([a-z-]+)` \|", page("certification.md"), re.M))
    assert {c for c in codes if c} <= rows, sorted(set(codes) - rows - {""})
    assert "on-axis" in rows


def test_every_figure_is_in_the_gallery():
    gallery = page("gallery.md")
    plotted = [n for n in jaxctcr.__all__
               if isinstance(getattr(jaxctcr, n), type) and callable(getattr(getattr(jaxctcr, n), "plot", None))]
    assert {"StabilityMap", "DominantMap", "CrossingCurves", "SimulationResult"} <= set(plotted)
    for name in plotted:
        assert f"jaxctcr.{name}.plot" in gallery, name
    # each is drawn in a code cell, not only named
    assert gallery.count("```{code-cell}") >= len(plotted)


def test_every_notebook_is_a_page():
    index = page("index.md")
    for nb in sorted((ROOT / "notebooks").glob("*.ipynb")):
        assert f"notebooks/{nb.stem}\n" in index, nb.name


def test_the_protocol_page_includes_the_file():
    assert "{include} ../hw/PROTOCOL.md" in page("protocol.md")
    assert (ROOT / "hw" / "PROTOCOL.md").exists()


def test_a_plot_cell_shows_its_figure_not_its_dict():
    """The hidden set-up cell of the executed notebooks: a dict of handles displays nothing (the
    inline figure is the output), any other dict displays as text."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from IPython.core.interactiveshell import InteractiveShell

    generate = importlib.import_module("generate")
    shell = InteractiveShell.instance()
    try:
        code = "\n".join(ln for ln in generate.SETUP_CELL.splitlines() if not ln.startswith("%"))
        assert shell.run_cell(code).success
        fig, ax = plt.subplots()
        handles = {"ax": ax, "lines": ax.plot([0, 1], [0, 1])}
        assert shell.display_formatter.format(handles) == ({}, {})
        data, _ = shell.display_formatter.format({"a": 1})
        assert data == {} or "'a': 1" in data.get("text/plain", "")
        plt.close(fig)
    finally:
        InteractiveShell.clear_instance()


def test_the_link_check_finds_a_broken_link(tmp_path):
    check_links = importlib.import_module("check_links")
    (tmp_path / "sub").mkdir()
    (tmp_path / "index.html").write_text(
        '<a href="sub/page.html#here">ok</a><a href="https://example.org/x">external</a>'
        '<a href="#top" id="top">self</a>')
    (tmp_path / "sub" / "page.html").write_text('<h1 id="here">x</h1><a href="../index.html">up</a>')
    assert check_links.broken_links(tmp_path) == []
    (tmp_path / "sub" / "page.html").write_text(
        '<h1 id="here">x</h1><a href="../missing.html">x</a><a href="../index.html#nope">y</a>')
    assert sorted(check_links.broken_links(tmp_path)) == [
        ("sub/page.html", "../index.html#nope"), ("sub/page.html", "../missing.html")]
    (tmp_path / "index.html").write_text('<a href="sub/page.html#here">gone anchor</a>')
    assert check_links.main([str(tmp_path)]) == 1
