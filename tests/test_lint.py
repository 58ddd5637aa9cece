"""The lint rules of pyproject.toml hold over the tree (complexity <= 15, statements <= 50,
imports sorted, no unused names): ruff, from the [dev] extra."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_ruff_passes():
    ruff = shutil.which("ruff") or str(Path(sys.executable).with_name("ruff"))
    if not Path(ruff).exists():
        pytest.skip("ruff is not installed: pip install -e '.[dev]'")
    r = subprocess.run([ruff, "check", "labkit", "calib", "chinet", "eval", "tests"],
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout[-4000:]
