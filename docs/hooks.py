"""MkDocs hook: the documentation's generated parts, made at build time so they cannot drift.

Each marker is a line of its own:

* ``<!-- cli-reference -->``: the help of ``apfjax`` and of every subcommand (and every
  generator of ``apfjax scenarios``), from the command line's own argument parser
  (``apfjax.cli.build_parser``), at a fixed width.
* ``<!-- performance:NAME -->``: a table made from the recorded benchmark results in
  ``benchmarks/results/`` (``benchmarks/results_tables.py``: ``TABLES[NAME]``), with the
  machine each result was recorded on.

An unknown marker, or a result file that is missing, fails the build.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
HELP_WIDTH = 100
# A marker is a line of its own (one quoted in a sentence, as in docs/development.md, stays).
CLI_MARKER = re.compile(r"^<!-- cli-reference -->$", re.MULTILINE)
PERFORMANCE_MARKER = re.compile(r"^<!-- performance:([A-Za-z0-9_]+) -->$", re.MULTILINE)


def _tables():
    """``benchmarks/results_tables.py`` by its path (it is not a package, and importing it
    starts nothing)."""
    spec = importlib.util.spec_from_file_location("apfjax_docs_results_tables", ROOT / "benchmarks" / "results_tables.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _parser() -> argparse.ArgumentParser:
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))  # this checkout's apfjax, not another installed one
    from apfjax.cli import build_parser

    return build_parser()


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _help(parser: argparse.ArgumentParser) -> str:
    """``parser``'s help at HELP_WIDTH columns, whatever the terminal."""
    before = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = str(HELP_WIDTH)
    try:
        return parser.format_help().rstrip()
    finally:
        if before is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = before


def _block(title: str, parser: argparse.ArgumentParser, level: int) -> str:
    return f"{'#' * level} `{title}`\n\n```text\n{_help(parser)}\n```\n"


def cli_reference() -> str:
    """Markdown: the help of ``apfjax`` and of each subcommand, in the parser's order."""
    parser = _parser()
    parts = [_block("apfjax", parser, 3)]
    for name, sub in _subcommands(parser).items():
        parts.append(_block(f"apfjax {name}", sub, 3))
        for generator, gen_parser in _subcommands(sub).items():
            parts.append(_block(f"apfjax {name} {generator}", gen_parser, 4))
    return "\n".join(parts)


def subcommand_names() -> list[str]:
    return list(_subcommands(_parser()))


def performance_table(name: str) -> str:
    tables = _tables()
    if name not in tables.TABLES:
        raise ValueError(f"unknown performance table {name!r} (known: {', '.join(tables.TABLES)})")
    return tables.TABLES[name](ROOT / "benchmarks" / "results")


def render(markdown: str) -> str:
    """``markdown`` with every marker replaced by what it stands for."""
    if CLI_MARKER.search(markdown):
        markdown = CLI_MARKER.sub(lambda _: cli_reference(), markdown)
    return PERFORMANCE_MARKER.sub(lambda m: performance_table(m.group(1)), markdown)


def on_page_markdown(markdown: str, page, config, files) -> str:
    return render(markdown)


def on_serve(server, config, builder):
    """``mkdocs serve`` rebuilds when the parser or a recorded result changes."""
    server.watch(str(ROOT / "apfjax" / "cli.py"))
    server.watch(str(ROOT / "benchmarks" / "results"))
    server.watch(str(ROOT / "benchmarks" / "results_tables.py"))
    return server
