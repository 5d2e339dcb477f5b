"""Rewrite the README's "Command-line options" section from the command parsers.

    python tools/readme_options.py            # rewrite README.md in place
    python tools/readme_options.py --check    # exit 1 if README.md is out of date
"""
from __future__ import annotations

import argparse
import importlib
import re
import sys
from pathlib import Path

from stiffflop_mj.cli.main import COMMANDS

README = Path(__file__).resolve().parents[1] / "README.md"
INTRO = "`stiffflop --help` lists the commands; `stiffflop COMMAND --help` shows every option with its default."


def _parser(name: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=f"stiffflop {name}")
    importlib.import_module(COMMANDS[name][0]).add_arguments(parser)
    return parser


def _help(formatter: argparse.HelpFormatter, action: argparse.Action) -> str:
    text = formatter._expand_help(action) if action.help else ""
    text = " ".join(text.split()).replace("|", "\\|")
    has_default = action.default not in (None, False, argparse.SUPPRESS) and "default" not in text
    return f"{text} (default {action.default})" if has_default else text


def command_section(name: str) -> str:
    """The heading, description, arguments and option table of one command, as Markdown."""
    parser = _parser(name)
    formatter = parser._get_formatter()
    lines = [f"### `stiffflop {name}`", "", COMMANDS[name][1], ""]
    positional = [a for a in parser._actions if not a.option_strings]
    for action in positional:
        lines.append(f"Argument `{formatter._format_args(action, action.dest.upper())}`: {_help(formatter, action)}")
    if positional:
        lines.append("")
    rows = [a for a in parser._actions if a.option_strings and not isinstance(a, argparse._HelpAction)]
    if rows:
        lines += ["| option | meaning |", "|---|---|"]
    for action in rows:
        flags = ", ".join(action.option_strings)
        args = formatter._format_args(action, action.dest.upper()) if action.nargs != 0 else ""
        cell = f"{flags} {args}".strip()
        lines.append(f"| `{cell}` | {_help(formatter, action)} |")
    return "\n".join(lines).rstrip("\n") + "\n"


def options_section() -> str:
    body = "\n".join(command_section(name) for name in COMMANDS)
    return f"## Command-line options\n\n{INTRO}\n\n{body}\n"


def main() -> int:
    text = README.read_text(encoding="utf-8")
    match = re.search(r"## Command-line options\n.*?(?=\n## )", text, flags=re.S)
    if match is None:
        print("README.md has no '## Command-line options' section", file=sys.stderr)
        return 1
    new = text[:match.start()] + options_section().rstrip("\n") + "\n" + text[match.end():]
    if "--check" in sys.argv[1:]:
        return int(new != text)
    README.write_text(new, encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
