"""Every code example of the README and of the engineers' documents runs as written.

- every ```python block of README.md, CONTRIBUTING.md and docs/*.md runs (in a scratch folder);
- every ``pcbfopt …`` command line of their ```bash blocks is accepted by the CLI's parser (the
  commands themselves are run by tests/test_cli.py and tests/test_demo.py; running them all here
  would repeat minutes of closed loops);
- every relative link of README.md points at a file that exists.
"""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from pcbfopt.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", ROOT / "CONTRIBUTING.md", *sorted((ROOT / "docs").glob("*.md"))]
README = ROOT / "README.md"


def _blocks(lang: str) -> list[tuple[str, int, str]]:
    out = []
    for doc in DOCS:
        for i, b in enumerate(re.findall(rf"```{lang}\n(.*?)```", doc.read_text(), flags=re.S)):
            out.append((doc.name, i, b))
    return out


PYTHON = _blocks("python")
COMMANDS = [
    (name, part.strip())
    for name, _, block in _blocks("bash")
    for line in re.sub(r"\\\n\s*", " ", block).splitlines()
    for part in re.split(r"&&|;", line)
    if part.strip().startswith("pcbfopt ")
]


def test_readme_has_python_examples():
    assert sum(name == "README.md" for name, _, _ in PYTHON) >= 2


@pytest.mark.parametrize(("doc", "index", "code"), PYTHON,
                         ids=[f"{d}-{i}" for d, i, _ in PYTHON])
def test_python_block_runs(doc, index, code, tmp_path):
    r = subprocess.run(
        [sys.executable, "-c", code],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert r.returncode == 0, r.stderr[-2000:]


def test_readme_has_commands():
    assert any(c.startswith("pcbfopt demo") for _, c in COMMANDS)


@pytest.mark.parametrize(("doc", "command"), COMMANDS, ids=[c for _, c in COMMANDS])
def test_command_line_is_accepted(doc, command):
    argv = shlex.split(command.split("#")[0])[1:]
    args = build_parser().parse_args(argv)  # argparse exits (a failure here) on a bad line
    assert callable(args.func)


def test_readme_links_exist():
    links = re.findall(r"\]\(([^)#]+)\)", README.read_text())
    local = [x for x in links if not re.match(r"[a-z]+://", x)]
    assert local, "the README links its figures and documents"
    missing = [x for x in local if not (ROOT / x).exists()]
    assert not missing, missing


def test_readme_status_list_is_the_code_s():
    """The statuses the README lists are exactly those a Solution can have."""
    from pcbfopt.program.solution import Status

    text = re.sub(r"\s+", " ", README.read_text())
    m = re.search(r"Statuses: ((?:`\w+`(?:, )?)+)\.", text)
    assert m, "README.md: no 'Statuses: `…`, …' sentence"
    assert set(re.findall(r"`(\w+)`", m.group(1))) == {s.value for s in Status}
