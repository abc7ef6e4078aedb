"""The guides in docs/ and the README's Python examples are runnable: each page's Python blocks,
in order, run as one script (the README's shell commands: tools/check_readme.py)."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = sorted(DOCS.glob("*.md"))
BLOCK = re.compile(r"^```python\n(.*?)^```", re.S | re.M)


def python_blocks(page: Path) -> list[str]:
    return BLOCK.findall(page.read_text(encoding="utf-8"))


def test_the_guides_are_there():
    assert {p.name for p in PAGES} >= {"add-a-backend.md", "add-a-learner.md", "add-a-task.md"}


@pytest.mark.parametrize("page", [*PAGES, ROOT / "README.md"], ids=lambda p: p.name)
def test_the_page_runs(page, tmp_path):
    blocks = python_blocks(page)
    assert blocks, f"{page.name} has no python example"
    script = tmp_path / f"{page.stem.replace('-', '_')}.py"
    script.write_text("\n\n".join(blocks), encoding="utf-8")
    proc = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_the_readme_shows_the_python_api_and_the_gym_environment():
    blocks = python_blocks(ROOT / "README.md")
    assert any("EpisodeManager" in b and "make_learner" in b for b in blocks)
    assert any('gym.make("wamctl/BallInCupDMP-v0")' in b for b in blocks)
