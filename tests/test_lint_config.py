"""The checks of .ci/run check everything: no module is exempt from mypy or ruff.

``ruff check`` and ``mypy`` pass only if their configuration does not hide a file;
these tests keep the exemptions from coming back (a module with errors is fixed,
not listed), and keep every suppression comment narrow (one named code).
"""
from __future__ import annotations

import io
import re
import tokenize
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
SOURCE_DIRS = ("wamctl", "drivers", "tasks", "tools", "tests")


def _python_files():
    for top in SOURCE_DIRS:
        for path in sorted((ROOT / top).rglob("*.py")):
            rel = path.relative_to(ROOT)
            if rel.parts[:2] in (("wamctl", "drivers"), ("wamctl", "tasks")):
                continue   # the links: their targets are visited once, under drivers/ and tasks/
            yield rel, path.read_text()


def test_mypy_ignores_errors_in_no_module():
    overrides = PYPROJECT["tool"]["mypy"].get("overrides", [])
    exempt = [o["module"] for o in overrides if o.get("ignore_errors")]
    assert not exempt, f"fix these modules instead of ignoring their errors: {exempt}"
    assert not PYPROJECT["tool"]["mypy"].get("ignore_errors")
    # Only third-party modules without stubs may be untyped imports.
    for o in overrides:
        modules = [o["module"]] if isinstance(o["module"], str) else o["module"]
        assert not [m for m in modules if m.split(".")[0] == "wamctl"], o


def test_ruff_exempts_no_file():
    lint = PYPROJECT["tool"]["ruff"]["lint"]
    assert not lint.get("per-file-ignores"), lint.get("per-file-ignores")
    assert not PYPROJECT["tool"]["ruff"].get("per-file-ignores")


def test_every_suppression_names_its_code():
    """A bare ``# type: ignore`` or ``# noqa`` hides every error of its line, future ones too."""
    bare = re.compile(r"#\s*(type:\s*ignore(?!\[)|noqa(?!:))")
    offenders = [f"{rel}:{token.start[0]}: {token.string}"
                 for rel, text in _python_files()
                 for token in tokenize.generate_tokens(io.StringIO(text).readline)
                 if token.type == tokenize.COMMENT and bare.search(token.string)]
    assert not offenders, "\n".join(offenders)
