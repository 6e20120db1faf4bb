"""The command-line reference as reStructuredText, walked from an argparse parser.

Pure Python (no Sphinx): ``reference_lines(jaxctcr.cli.build_parser())`` is what the
``.. jaxctcr-cli::`` directive (jaxctcr_cli.py) parses, one section per subcommand, so a new verb
appears in the reference without editing the site.
"""

from __future__ import annotations

import argparse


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
