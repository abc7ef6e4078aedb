"""The sources stand on their own: no pointer to a file or a discussion outside the repository.

A reader of the installed package (or of a clone) has the repository and public
sources only. A docstring or comment that says "see reference/x.md §3", "the
issue" or names a path on the machine it was written on points at nothing; the
fact it relies on belongs in the text, or the public source it comes from (a
paper, a manual, a libbarrett file) is cited instead.
"""
from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: What is read: the package (``wamctl/drivers`` and ``wamctl/tasks`` are links to
#: ``drivers/`` and ``tasks/``, read once there), its tests, tools, docs and build files.
TREES = ("wamctl", "drivers", "tasks", "tests", "tools", "docs", ".ci")
FILES = ("README.md", "pyproject.toml", "constraints.txt")
SUFFIXES = {".py", ".md", ".txt", ".toml", ".xml", ".json", ".sh", ".cfg", ""}

#: Pointers that lead out of the repository.
OUTSIDE = re.compile("|".join([
    r"shared/reference",                            # the folder of notes the project was built from
    r"\breference/[\w.-]+\.md",
    r"\b(power-and-baselines|ballcup-models|control-loop|dependencies|wam-can-protocol|"
    r"kober-peters-2008-power|vcan-vm)\.md\b",     # its notes by name
    r"\b(realism-and-anchors|style-anchors)\b",
    r"\bDESIGN\.md\b",
    r"(?<![\w.])/work/",                            # a path of the machine it was written on
    r"\bthe issue\b",                               # a discussion the reader has not seen
    r"\bissue \d+\b",                               # ... by number (upstream ones are "#123")
]), re.IGNORECASE)


def _files():
    for top in TREES:
        for path in sorted((ROOT / top).rglob("*")):
            rel = path.relative_to(ROOT)
            if rel.parts[:2] in (("wamctl", "drivers"), ("wamctl", "tasks")) or not path.is_file():
                continue
            if "__pycache__" in rel.parts or path.suffix not in SUFFIXES or path == Path(__file__).resolve():
                continue
            yield rel, path
    for name in FILES:
        yield Path(name), ROOT / name


def _hits(text: str) -> list[tuple[int, str]]:
    return [(n, line.strip()) for n, line in enumerate(text.splitlines(), 1) if OUTSIDE.search(line)]


def test_nothing_points_outside_the_repository():
    offenders = [f"{rel}:{n}: {line}" for rel, path in _files()
                 for n, line in _hits(path.read_text(errors="replace"))]
    assert not offenders, "cite the public source or state the fact instead:\n" + "\n".join(offenders)


def test_the_check_sees_each_kind_of_pointer():
    """Each pattern catches what it is for, and leaves public citations alone."""
    caught = ['see ``reference/power-and-baselines.md`` §1.3', "(shared/reference/ballcup-models.md §6.3)",
              "dependencies.md pitfall 11", "(control-loop.md).", "realism-and-anchors",
              "Targets from the issue", "issue 6, DESIGN.md", "/work/venv/bin/python"]
    kept = ["MuJoCo issues #263 and #1212", "libbarrett's src/products/property_list.cpp",
            "Kober & Peters (2008), §3.4", "wamctl/controllers.py", "docs/add-a-task.md",
            "tests/test_power_kober1d.py", "the reference trajectory", "import wamctl.loop",
            "tools/run-in-vcan-vm.sh", "control-loop tests", "[project.optional-dependencies]"]
    assert [bool(_hits(text)) for text in caught] == [True] * len(caught)
    assert [bool(_hits(text)) for text in kept] == [False] * len(kept)
