import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"

# Numba compiles each kernel once per machine (cache=True) into the folder pipeline/__init__.py
# names from the source's hash; tests must not pay it per test.


@pytest.fixture
def default_config_text() -> str:
    return (CONFIGS / "bouncing_330.yaml").read_text()


# The files of the slowest tests (CI log of 2026-12-18, fresh clone: the sweep fixture 104 s, the
# one-photo posterior 82 s, the batch tracer's cold compile of its parallel kernel 129 s, the
# small calibration 179 s before it was halved) go first, so that
# pytest-xdist (--dist loadfile, in pyproject.toml's addopts) starts them at once instead of
# leaving one to run alone at the end. The sort is stable: each file keeps its own order.
SLOW_FILES_FIRST = ("test_workflow.py", "test_chain.py", "test_stratified.py", "test_sample.py")


def pytest_collection_modifyitems(items: list) -> None:
    def rank(item) -> int:
        name = item.path.name
        return SLOW_FILES_FIRST.index(name) if name in SLOW_FILES_FIRST else len(SLOW_FILES_FIRST)

    items.sort(key=rank)


def pytest_sessionstart(session) -> None:
    """Under pytest-xdist, compile the Numba kernels once (``rrte compile``) before the workers start.

    Otherwise, on a fresh clone every worker, and every CLI subprocess the tests start before a
    cache file is written, compiles the same kernels: ~300 s of the suite's wall time there,
    against ~80 s for the two compile processes. Runs only in the controlling process; a
    failure is reported and the tests, which will meet it again, go on.
    """
    config = session.config
    if hasattr(config, "workerinput") or not config.getoption("numprocesses", None):
        return
    from pipeline.workflow import compile as compile_cmd

    tw = config.get_terminal_writer()
    try:
        took = compile_cmd.compile_kernels(progress=lambda line: tw.line(f"rrte compile: {line}"))
        tw.line(f"rrte compile: Numba kernels cached ({', '.join(f'{k} {v:.0f} s' for k, v in took.items())})")
    except Exception as exc:  # the tests that use the failing stage report it properly
        tw.line(f"rrte compile failed ({exc.__class__.__name__}: {exc}); the tests compile as they go", red=True)
