"""The house rules, checked on every run of the test command: layering, style, module size.

* ``lint-imports``: the import-linter contracts in pyproject.toml (layers, pure core, zenoh
  and rerun at the edge, one module per subcommand, raw config resolved once);
* ``ruff check``: style (pyproject.toml's [tool.ruff]);
* no module over 400 lines unless its opening docstring says why (a line starting ``Size:``).
"""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("cmda", "agent", "coordinator", "netem")
MAX_LINES = 400


def _tool(name: str) -> str:
    exe = Path(sys.executable).with_name(name)
    found = str(exe) if exe.exists() else shutil.which(name)
    if found is None:
        pytest.fail(f"{name} is not installed: it is part of the test extra (pip install -e '.[test]')")
    return found


def test_import_contracts_are_kept():
    r = subprocess.run([_tool("lint-imports")], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    assert " 0 broken" in r.stdout


def test_ruff_style():
    r = subprocess.run([_tool("ruff"), "check", "--no-cache", "."], cwd=ROOT, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]


def test_modules_are_small_or_say_why():
    big = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            n = len(path.read_text().splitlines())
            if n <= MAX_LINES:
                continue
            doc = ast.get_docstring(ast.parse(path.read_text())) or ""
            if not any(line.startswith("Size:") for line in doc.splitlines()):
                big.append(f"{path.relative_to(ROOT)} ({n} lines)")
    assert not big, f"modules over {MAX_LINES} lines without a 'Size:' reason in their docstring: {big}"
