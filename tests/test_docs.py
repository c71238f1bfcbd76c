"""The documentation: the site builds with ``mkdocs build --strict`` and its generated
command reference covers every command; the README stays a short user guide whose test
command is what CI runs and whose quickstart prints what it quotes."""

import os
import re
import shlex
import subprocess
import sys

import pytest

from tests.helpers import ROOT, cli

README = ROOT / "README.md"
CI = ROOT / ".ci" / "run"
QUICKSTART = ROOT / "docs" / "quickstart.md"
CI_ONLY = {"python -m pip install -q --upgrade pip"}  # what CI adds to the README's commands


def fenced_blocks(text: str) -> list[tuple[str, str]]:
    """[(language, body)] of the fenced code blocks of a Markdown text, in order."""
    return [(m.group(1), m.group(2)) for m in re.finditer(r"^```(\w*)\n(.*?)^```$", text, re.DOTALL | re.MULTILINE)]


def section(text: str, heading: str) -> str:
    """From the level-2 heading that starts with ``heading`` to the next one."""
    start = text.index(f"\n## {heading}")
    end = text.find("\n## ", start + 1)
    return text[start:] if end < 0 else text[start:end]


def commands(body: str) -> list[str]:
    """The commands of a shell block or script: one per line and per ``&&``, comments and
    blank lines left out, words normalised by shlex."""
    out = []
    for line in body.splitlines():
        line = line.split(" #")[0].strip()
        if not line or line.startswith("#"):
            continue
        out += [shlex.join(shlex.split(part)) for part in line.split("&&")]
    return out


def ci_commands() -> list[str]:
    """.ci/run's commands without its setup (``set``, ``cd``, the ``if ... fi`` that installs
    Chromium) and without the lines in CI_ONLY."""
    kept, depth = [], 0
    for line in CI.read_text().splitlines():
        word = line.strip().split(" ", 1)[0]
        depth += word == "if"
        if depth == 0 and word not in ("set", "cd"):
            kept.append(line)
        depth -= word == "fi"
    return [c for c in commands("\n".join(kept)) if c not in CI_ONLY]


def test_readme_test_command_is_what_ci_runs():
    text = README.read_text()
    blocks = [body for lang, body in fenced_blocks(section(text, "Two commands")) if lang == "bash"]
    assert len(blocks) == 2, "the README's two commands: the main job and the tests"
    main_job, tests = blocks
    assert commands(main_job)[-1] == "apfjax sweep"
    assert commands(tests) == ci_commands()
    assert any(c.startswith("python -m mkdocs build --strict") for c in ci_commands())
    assert any(c.startswith("python -m pytest") for c in ci_commands())


def test_readme_is_a_short_user_guide():
    text = README.read_text()
    assert len(text.splitlines()) <= 250
    assert not re.search(r"#\d+", text), "no issue numbers"
    assert not re.search(r"\bissues?\b", text, re.IGNORECASE)
    assert not re.search(r"\brevisions?\b", text, re.IGNORECASE)
    for symbol in ("σ", "w2", "κ", "λ", "η", "ρ0"):
        assert re.search(rf"^\| {symbol} \|", text, re.MULTILINE), symbol
    for command in ("sweep", "compare", "report", "export", "plan", "scenarios", "view"):
        assert f"apfjax {command} " in section(text, "Commands"), command
    for target in re.findall(r"\]\(([^)#:]+)(?:#[^)]*)?\)", text):  # relative links lead somewhere
        assert (ROOT / target).exists(), target


def test_user_documents_tell_no_development_history():
    for path in [README, *sorted((ROOT / "docs").glob("*.md"))]:
        text = path.read_text()
        for pattern in (r"\bissues? \d", r"\brevisions?\b", r"\bthis work\b", r"\bhanded.in\b", r"\bbaseline revision\b"):
            assert not re.search(pattern, text, re.IGNORECASE), (path.name, pattern)


def test_every_page_is_in_the_navigation():
    config = (ROOT / "mkdocs.yml").read_text()
    pages = {p.name for p in (ROOT / "docs").glob("*.md")}
    assert pages == set(re.findall(r":\s+([\w.-]+\.md)\s*$", config, re.MULTILINE))


@pytest.mark.slow  # the documentation site built
def test_mkdocs_build_strict(tmp_path):
    """The site builds with no warning, and its command reference holds the help of every
    command of the parser (and of every generator of ``apfjax scenarios``)."""
    pytest.importorskip("mkdocs")
    pytest.importorskip("mkdocstrings")
    site = tmp_path / "site"
    done = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--config-file", str(ROOT / "mkdocs.yml"),
                           "--site-dir", str(site)], cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})
    assert done.returncode == 0, done.stderr
    assert "WARNING" not in done.stderr, done.stderr

    import argparse

    from apfjax.cli import build_parser

    def subcommands(parser):
        return next((a.choices for a in parser._actions if isinstance(a, argparse._SubParsersAction)), {})

    reference = (site / "commands" / "index.html").read_text()
    names = list(subcommands(build_parser()))
    assert {"sweep", "compare", "report", "export", "plan", "scenarios", "view"} <= set(names)
    for name, sub in subcommands(build_parser()).items():
        assert f"usage: apfjax {name} " in reference, name
        for generator in subcommands(sub):
            assert f"usage: apfjax {name} {generator} " in reference, generator
    for page in site.rglob("*.html"):
        text = page.read_text()
        assert "<!-- performance:" not in text and "<!-- cli-reference -->" not in text, page
    performance = (site / "performance" / "index.html").read_text()
    for result in (ROOT / "benchmarks" / "results").glob("*.json"):  # every recorded result has its table
        assert re.search(rf"Recorded on: [^<]*; <code>python benchmarks/{result.stem}\.py", performance), result.name


def quickstart_parts(text: str, heading: str) -> tuple[str, list[str], list[str]]:
    """(the sweep file, the apfjax commands, the quoted output lines) of a quickstart section."""
    blocks = fenced_blocks(section(text, heading))
    toml = [body for lang, body in blocks if lang == "toml"]
    shell = [c for lang, body in blocks if lang == "bash" for c in commands(body) if c.startswith("apfjax ")]
    quoted = [line for lang, body in blocks if lang in ("", "text") for line in body.splitlines()]
    assert len(toml) == 1 and shell and quoted, heading
    return toml[0], shell, quoted


@pytest.mark.slow
def test_the_quickstart_prints_what_it_quotes(tmp_path):
    """The README's quickstart (and the quickstart page's, the same one) run as written: the
    sweep file, the sweep, compare and report; every line they quote (but an elided one,
    with "...") is a line the commands printed."""
    toml, shell, quoted = quickstart_parts(README.read_text(), "Quickstart")
    toml_page, shell_page, quoted_page = quickstart_parts(QUICKSTART.read_text(), "A first question")
    assert (toml, shell) == (toml_page, shell_page)
    sweep_file = next(shlex.split(c)[2] for c in shell if c.startswith("apfjax sweep "))
    (tmp_path / sweep_file).write_text(toml)
    printed = set()
    for command in shell:
        done = cli(*shlex.split(command)[1:], cwd=tmp_path)
        assert done.returncode == 0, (command, done.stderr)
        printed |= {line.rstrip() for line in done.stdout.splitlines()}
    for line in quoted + quoted_page:
        assert "..." in line or line.rstrip() in printed, line
    assert (tmp_path / "runs" / "q" / "report.html").is_file()


@pytest.mark.slow
def test_the_sensitivity_example_prints_what_it_quotes(shared_cli):
    """The README's sensitivity example run as written (from the repository's root, into a
    temporary runs folder): every line it quotes is a line the commands printed. (Its
    sweep is run once a session: tests/test_report_browser.py opens its report.)"""
    text = section(README.read_text(), "Which parameter matters?")
    blocks = fenced_blocks(text)
    shell = [c for lang, body in blocks if lang == "bash" for c in commands(body)]
    quoted = [line for lang, body in blocks if lang in ("", "text") for line in body.splitlines()]
    assert len(shell) == 2 and quoted and shell[0].startswith("apfjax sweep ") and " runs/s" in shell[0]
    out, done = shared_cli(*(a.replace("runs/s", "{out}") for a in shlex.split(shell[0])[1:]))
    assert done.returncode == 0, (shell[0], done.stderr)
    printed = {line.rstrip() for line in done.stdout.splitlines()}
    for command in shell[1:]:
        done = cli(*(a.replace("runs/s", str(out)) for a in shlex.split(command)[1:]), cwd=ROOT)
        assert done.returncode == 0, (command, done.stderr)
        printed |= {line.rstrip() for line in done.stdout.splitlines()}
    for line in quoted:
        assert "..." in line or line.rstrip() in printed, line


def test_the_barn_pages_measured_blocks_are_the_scripts():
    """Every measured block of docs/barn.md follows a marker that docs/make_barn.py fills
    (and it fills no other), none is empty, and the picture it draws is there."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_barn", ROOT / "docs" / "make_barn.py")
    make_barn = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(make_barn)
    text = make_barn.PAGE.read_text()
    blocks = {m.group(2): m.group(3) for m in make_barn.FENCE.finditer(text)}
    documented = set(re.findall(r"^\* ``(\w+)``:", make_barn.__doc__, re.MULTILINE))
    assert blocks and set(blocks) == documented
    assert text.count("<!-- barn:") == len(blocks)
    assert all(body.strip() for body in blocks.values())
    assert make_barn.PICTURE.name in text and make_barn.PICTURE.is_file()
    assert "apfjax sweep sweeps/barn.toml: " in blocks["wall"] and "exact McNemar" in blocks["best"]
