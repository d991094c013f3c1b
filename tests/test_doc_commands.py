"""Every `acot` command line written in the docs parses: its command exists and tyro accepts each flag and value
(parsed only, nothing runs). A flag renamed in the code or a value the CLI refuses fails here."""

import functools
import inspect
import re
import shlex
from pathlib import Path

import pytest

import acot.cli as cli

ROOT = Path(__file__).resolve().parent.parent
PAGES = ["README.md", *sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / "docs").glob("*.md")),
         "results/research/README.md", "benchmarks/README.md", "tests/README.md"]  # fmt: skip


def command_lines(text: str) -> list[str]:
    """The `acot ...` command lines of TEXT's fenced bash blocks, continuation lines joined, comments dropped, and
    the block's own variables (`R="..."`) filled in."""
    lines = []
    for block in re.findall(r"```(?:bash|sh|console)?\n(.*?)```", text, flags=re.S):
        variables = {}
        for line in block.replace("\\\n", " ").splitlines():
            line = re.sub(r"\s+#.*$", "", line.strip().removeprefix("$ "))
            if assignment := re.fullmatch(r'([A-Z_]+)="([^"]*)"', line):
                variables[assignment[1]] = assignment[2]
            elif re.match(r"(\.venv/bin/)?acot ", line):
                lines.append(re.sub(r"\$([A-Z_]+)", lambda m, known=variables: known.get(m[1], m[0]), line))
    return lines


DOCUMENTED = [(page, line) for page in PAGES if (ROOT / page).is_file()
              for line in command_lines((ROOT / page).read_text())]  # fmt: skip


class Parsed(Exception):
    pass


def _parse_only(real):
    def cli_(target, **kwargs):
        real(functools.wraps(target)(lambda *a, **k: None) if inspect.isfunction(target) else target, **kwargs)
        raise Parsed

    return cli_


def test_the_pages_document_commands():
    assert len(DOCUMENTED) > 40 and {page for page, _ in DOCUMENTED} >= {"README.md", "results/research/README.md"}


@pytest.mark.parametrize(("page", "line"), DOCUMENTED, ids=[f"{p}:{i}" for i, (p, _) in enumerate(DOCUMENTED)])
def test_a_documented_command_parses(page, line, monkeypatch):
    import tyro

    monkeypatch.setattr(cli.tyro, "cli", _parse_only(tyro.cli))
    argv = shlex.split(line)[1:]
    argv = argv[: argv.index("|")] if "|" in argv else argv
    with pytest.raises(Parsed):
        cli.main(argv)
