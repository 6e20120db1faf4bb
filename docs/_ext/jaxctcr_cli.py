"""``.. jaxctcr-cli::``: the command-line reference, walked from ``jaxctcr.cli.build_parser()``.

Every subcommand of the parser gets a section (its usage, description and every argument with its
help), so a new verb appears in the reference without editing the site.
"""

from __future__ import annotations

import argparse

from docutils import nodes
from docutils.statemachine import StringList
from sphinx.util.docutils import SphinxDirective
from sphinx.util.nodes import nested_parse_with_titles


def _literal(text: str) -> str:
    """Inline literal that survives any characters argparse puts in a metavar."""
    return ":literal:`" + text.replace("\\", "\\\\").replace("`", "\\`") + "`"


def _plain(text: str) -> str:
    for ch in "\\*`|_[":
        text = text.replace(ch, "\\" + ch)
    return text


def subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _help_of(parser: argparse.ArgumentParser, action: argparse.Action) -> str:
    if action.help in (None, argparse.SUPPRESS):
        return ""
    return parser._get_formatter()._expand_help(action)


def argument_lines(parser: argparse.ArgumentParser) -> list[str]:
    lines = []
    for action in parser._actions:
        if isinstance(action, (argparse._HelpAction, argparse._SubParsersAction)):
            continue
        if action.help == argparse.SUPPRESS:
            continue
        if action.option_strings:
            if action.nargs == 0:
                head = ", ".join(action.option_strings)
            else:
                metavar = parser._get_formatter()._format_args(action, action.dest.upper())
                head = ", ".join(f"{o} {metavar}" for o in action.option_strings)
        else:
            head = parser._get_formatter()._format_args(action, action.dest)
        lines += [_literal(head), "   " + (_plain(_help_of(parser, action)) or "(no help text)"), ""]
    return lines


def reference_lines(parser: argparse.ArgumentParser) -> list[str]:
    lines = [".. code-block:: text", ""]
    lines += ["   " + ln for ln in parser.format_usage().rstrip().splitlines()] + [""]
    if parser.description:
        lines += [_plain(parser.description), ""]
    for verb, sub in subcommands(parser).items():
        title = f"jaxctcr {verb}"
        lines += [f".. _cli-{verb}:", "", title, "-" * len(title), ""]
        lines += [".. code-block:: text", ""]
        lines += ["   " + ln for ln in sub.format_usage().rstrip().splitlines()] + [""]
        if sub.description:
            lines += [_plain(sub.description), ""]
        args = argument_lines(sub)
        if args:
            lines += args
    return lines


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
