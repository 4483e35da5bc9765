import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
BRACE_BIN = REPO / "target" / "release" / "brace"


@pytest.fixture(scope="session")
def brace_bin() -> Path:
    """The release binary (built by scripts/setup.sh / scripts/test.sh; never rebuilt per test)."""
    if not BRACE_BIN.exists():
        subprocess.run(["cargo", "build", "--release", "--quiet", "--bin", "brace"], cwd=REPO, check=True)
    return BRACE_BIN


def brace_env() -> dict:
    env = dict(os.environ)
    env["BRACE_ROOT"] = str(REPO)
    env.setdefault("BRACE_PYTHON", str(REPO / ".venv" / "bin" / "python"))
    return env
