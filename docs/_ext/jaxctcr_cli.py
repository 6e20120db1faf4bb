"""``.. jaxctcr-cli::``: the command-line reference, walked from ``jaxctcr.cli.build_parser()``.

Every subcommand of the parser gets a section (its usage, description and every argument with its
help; see cli_reference.py), so a new verb appears in the reference without editing the site.
"""

from __future__ import annotations

from docutils import nodes
from docutils.statemachine import StringList
from sphinx.util.docutils import SphinxDirective
from sphinx.util.nodes import nested_parse_with_titles

from cli_reference import reference_lines


class JaxctcrCli(SphinxDirective):
    has_content = False

    def run(self):
        from jaxctcr.cli import build_parser

        node = nodes.section()
        node.document = self.state.document
        content = StringList(reference_lines(build_parser()), source="jaxctcr.cli.build_parser()")
        nested_parse_with_titles(self.state, content, node)
        return node.children


def setup(app):
    app.add_directive("jaxctcr-cli", JaxctcrCli)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
