"""The project speaks of the software only, and the README's option tables match the command line.

1. README.md, docs/*.md and every Python file under stiffflop_mj/, experiments/ and tests/ are free of
   phrases that narrate how the project was developed (working sessions, earlier runs, the host's speed
   on a given day). A teleoperation session or pytest's session scope is software, not history: the word
   "session" only counts with a word that places it in time ("this session", "the tenth session").
2. Under "## Command-line options", each command of ``stiffflop_mj.cli.main.COMMANDS`` has a heading
   naming it, and the table rows under that heading list exactly the options of its parser.
"""

from __future__ import annotations

import argparse
import importlib
import re
from pathlib import Path

from stiffflop_mj.cli.main import COMMANDS

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"

ORDINALS = (r"first|second|third|fourth|fifth|sixth|seventh|eighth|ninth|tenth|eleventh|twelfth|\w+teenth"
            r"|\w+tieth|\d+(?:st|nd|rd|th)")
HISTORY_PHRASES = [
    rf"\b(this|that|previous|earlier|later|next|{ORDINALS}) sessions?('s)?\b",
    r"\bsession by session\b",
    r"\bearlier (run|runs|install|installs|version|versions|implementation|code)\b",
    r"\bprevious(ly)? (run|runs|implementation|version|default|defaults|install)\b",
    r"\bwhat an earlier\b",
    r"\b(working )?periods? \d",
    r"\bnumbered (working )?periods?\b",
    r"\b(this|the) (machine|host|box) (was|is) (slow|fast|slower|faster|loaded)\b",
    r"\b(host|machine) is (slower|faster) today\b",
    r"\btoday\b",
    r"\bmoved from the README\b",
    r"\bbefore the default changed\b",
    r"\bis no longer (asserted|the default|used)\b",
    r"\bwas changed\b",
    r"(^|#|\(|\*\*)[ \t]*new: ",
]
HISTORY = re.compile("|".join(f"(?:{p})" for p in HISTORY_PHRASES), re.IGNORECASE)
# A line can match only if it holds one of these words (a cheap test before the regular expression).
HISTORY_WORDS = ("session", "earlier", "previous", "period", "machine", "host", "box", "today", "readme",
                 "default changed", "no longer", "was changed", "new:")


def _scanned_files() -> list[Path]:
    """README.md, docs/*.md and the Python files of the package, the scripts and the tests."""
    files = [README, *sorted((ROOT / "docs").glob("*.md"))]
    for folder in ("stiffflop_mj", "experiments", "tests"):
        files += sorted(p for p in (ROOT / folder).rglob("*.py") if "__pycache__" not in p.parts)
    return [f for f in files if f.resolve() != Path(__file__).resolve()]


def history_mentions(files: list[Path]) -> list[str]:
    """'path:line: text' of every line that narrates development history."""
    hits = []
    for path in files:
        for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
            lower = line.lower()
            if any(word in lower for word in HISTORY_WORDS) and HISTORY.search(line):
                hits.append(f"{path.relative_to(ROOT)}:{number}: {line.strip()}")
    return hits


def test_the_history_patterns_catch_narration_and_spare_the_software() -> None:
    for narration in ("as this session printed", "in the tenth session", "an earlier run printed",
                      "the previous implementation", "working period 3", "the host is slower today"):
        assert HISTORY.search(narration), narration
    for software in ("a teleoperation session", "a recorded session CSV", "the session's links",
                     'scope="session"', "the end of the session", "a period of 2 s",
                     "built once per test session", "def f(old: Any, new: dict) -> None:", "run one session"):
        assert not HISTORY.search(software), software


def test_no_development_history_in_docs_and_code() -> None:
    hits = history_mentions(_scanned_files())
    assert not hits, f"{len(hits)} lines narrate development history:\n" + "\n".join(hits)


def _command_parser(name: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=f"stiffflop {name}")
    importlib.import_module(COMMANDS[name][0]).add_arguments(parser)
    return parser


def parser_options(parser: argparse.ArgumentParser) -> list[tuple[str, ...]]:
    """The option strings of each optional argument of parser, -h/--help left out."""
    return [tuple(a.option_strings) for a in parser._actions
            if a.option_strings and not isinstance(a, argparse._HelpAction)]


def readme_option_tables(text: str) -> dict[str, set[str]]:
    """Heading -> the options (``--name``, ``-x``) named in the first cell of its table rows, in the
    README's "Command-line options" section."""
    section = text.split("## Command-line options", 1)[1] if "## Command-line options" in text else ""
    section = re.split(r"\n## ", section, maxsplit=1)[0]
    tables: dict[str, set[str]] = {}
    heading = ""
    for line in section.splitlines():
        if line.startswith("#"):
            heading = line.lstrip("#").strip()
            tables.setdefault(heading, set())
        elif line.startswith("|") and heading:
            first = line.strip("|").split("|", 1)[0]
            tables[heading] |= set(re.findall(r"`(--?[A-Za-z][\w-]*)", first))
    return tables


def _names_command(heading: str, name: str) -> bool:
    return re.search(rf"(?<![\w-]){re.escape(name)}(?![\w-])", heading) is not None


def test_readme_option_tables_match_argparse() -> None:
    tables = readme_option_tables(README.read_text(encoding="utf-8"))
    problems = []
    for name in COMMANDS:
        headings = [h for h in tables if _names_command(h, name)]
        options = parser_options(_command_parser(name))
        if not headings and options:
            problems.append(f"{name}: no heading under 'Command-line options' names this command")
            continue
        documented = set().union(*(tables[h] for h in headings)) if headings else set()
        known = {s for strings in options for s in strings} | {"-h", "--help"}
        problems += [f"{name}: {'/'.join(s)} is missing from the README table"
                     for s in options if not documented & set(s)]
        problems += [f"{name}: the README lists {o}, which the parser does not have"
                     for o in sorted(documented - known)]
    assert not problems, "\n".join(problems)


def test_option_tables_are_read_per_heading() -> None:
    text = ("# x\n## Command-line options\n### `stiffflop experiment`, `stiffflop sweep`\n| option | default |\n"
            "|---|---|\n| `--runs N`, `-r` | 30 (`--quick`: 2) |\n### `stiffflop list`\n## Outputs\n| `--out` | |\n")
    tables = readme_option_tables(text)
    assert tables == {"`stiffflop experiment`, `stiffflop sweep`": {"--runs", "-r"}, "`stiffflop list`": set()}
    assert _names_command("`stiffflop sweep`", "sweep") and not _names_command("`stiffflop sweep-all`", "sweep")
