import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"

# Numba compiles each kernel once per machine (cache=True); tests must not pay it per test.
os.environ.setdefault("NUMBA_CACHE_DIR", str(ROOT / ".numba_cache"))


@pytest.fixture
def default_config_text() -> str:
    return (CONFIGS / "bouncing_330.yaml").read_text()
