"""The docs stay true: every block marked runnable (a fence opened with ``sh runnable`` or ``python runnable``)
in the README and docs/ runs as a user would type it — a shell script with the venv's ``mavswarm`` on the
PATH, a Python script with the venv's Python — in a fresh folder, and succeeds; the README fits on a page; every
page of docs/ starts with the command a user types; every relative link resolves; the README's CLI table
names every verb the CLI has."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import ROOT, leftover, run_cli

PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```(\w*)([^\n]*)\n(.*?)^```", re.M | re.S)
LINK = re.compile(r"\]\(([^)\s]+)\)")


def _blocks(page: Path):
    for m in FENCE.finditer(page.read_text()):
        yield m.group(1), m.group(2).split(), m.group(3)


RUNNABLE = [(page, lang, script) for page in PAGES for lang, tags, script in _blocks(page) if "runnable" in tags]


def test_there_are_runnable_blocks_and_they_are_shell_or_python():
    assert len(RUNNABLE) >= 6
    for page in PAGES:
        for lang, tags, _ in _blocks(page):
            assert "runnable" not in tags or lang in ("sh", "python"), (page.name, lang)


@pytest.mark.parametrize("page, lang, script", RUNNABLE, ids=[f"{p.stem}-{i}" for i, (p, _, _) in enumerate(RUNNABLE)])
def test_a_runnable_block_runs_as_typed(page, lang, script, tmp_path):
    env = dict(os.environ, PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    cmd = ["bash", "-euo", "pipefail", "-c", script] if lang == "sh" else [sys.executable, "-c", script]
    r = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=600, stdin=subprocess.DEVNULL)
    assert r.returncode == 0, f"{page.name}:\n{script}\nexit {r.returncode}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    assert leftover(str(tmp_path)) == []


def test_the_readme_fits_on_a_page_and_names_every_verb():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 250
    usage = run_cli("--help").stdout
    verbs = re.search(r"\{([a-z,]+)\}", usage).group(1).split(",")
    assert len(verbs) >= 10
    missing = [v for v in verbs if f"`mavswarm {v}" not in text]
    assert not missing, f"the README's CLI table does not name {missing}"


@pytest.mark.parametrize("page", [p for p in PAGES if p.parent.name == "docs"], ids=lambda p: p.stem)
def test_every_page_starts_with_the_command_a_user_types(page):
    lines = page.read_text().splitlines()
    assert lines[0].startswith("# ")
    first = next(line for line in lines[1:] if line.strip())
    assert first.startswith("```sh"), f"{page.name}: starts with {first!r}, not a command"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.stem)
def test_every_relative_link_resolves(page):
    text = FENCE.sub("", page.read_text())
    for target in LINK.findall(text):
        if re.match(r"[a-z]+:", target) or target.startswith("#"):
            continue
        path = (page.parent / target.split("#", 1)[0]).resolve()
        assert path.exists(), f"{page.name}: {target} does not exist"
