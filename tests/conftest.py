import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"

# Numba compiles each kernel once per machine (cache=True) into the folder pipeline/__init__.py
# names from the source's hash; tests must not pay it per test.


@pytest.fixture
def default_config_text() -> str:
    return (CONFIGS / "bouncing_330.yaml").read_text()


# pytest-xdist runs the suite with ``--dist loadgroup`` (pyproject.toml's addopts): a work unit is an
# ``xdist_group``, run whole by one worker, so the module fixtures of a group are built once. By
# default a test's group is its file (what ``--dist loadfile`` did); SPLIT_GROUPS gives a slow test
# that shares no fixture with the rest of its file its own group, so that the two slowest pieces of
# work (test_chain's fit fixture and its one-photo posterior, ~130 s each on a quiet machine,
# 2026-12-18) run side by side on two workers instead of one after the other.
SPLIT_GROUPS = {
    "test_chain.py::test_one_photo_posterior_with_cli_defaults": "test_chain.py::one_photo",
    "test_extract_render.py::test_bright_render_standard_errors_are_honest": "test_extract_render.py::bright",
    "test_workflow.py::test_interrupted_chain_is_continued": "test_workflow.py::chain",
    # the bench's render part reads the render tests' session fixture below: the same worker
    "test_centerline.py::test_bench_extract_keys_small": "test_extract_render.py",
    # the image-offset model's clipped-photo test reads the same render
    "test_image_offset_photo.py::test_prediction_follows_the_extractor_on_a_clipped_photo": "test_extract_render.py",
    # renders its own crop three times (~25 s at load 4): no fixture shared with test_render's rest
    "test_render.py::test_default_beam_core_noise_is_below_the_bar_and_matches_a_dense_bundle": "test_render.py::noise",
}

# The groups go out in this order, the slowest first (longest first is what keeps two workers
# finishing together). pytest-xdist's loadgroup scheduler hands a worker its next group as soon as
# it has 2 tests or fewer left, so a one-test group (the one-photo posterior) brings the next group
# along at once. Quiet fresh-clone run of 2026-12-22 (301-361 s), less issue 15's cuts: the
# workflow file ~125 s (its sweep fixture 110 s with three good points, two now), test_sample ~90 s
# (its calibration 60 s; its MAP fits now a fifth of the budget), test_extract_render with
# test_centerline's bench ~60 s, test_chain ~55 s, its one-photo posterior 75 s (sigma0 free now,
# converging in 2100 steps instead of 3600), test_render ~45 s (two 17 s tests), the interrupted
# chain 33 s, the bright render ~20 s; every other group follows in collection order. The sort is
# stable: a group keeps its tests' order.
SLOW_GROUPS_FIRST = ("test_workflow.py", "test_sample.py", "test_extract_render.py", "test_chain.py",
                     "test_chain.py::one_photo", "test_render.py", "test_workflow.py::chain",
                     "test_extract_render.py::bright", "test_report.py", "test_render.py::noise", "test_split_photo_model.py",
                     "test_image_offset_photo.py", "test_centerline.py", "test_stratified.py")


def _group(item) -> str:
    name = item.path.name
    return SPLIT_GROUPS.get(f"{name}::{getattr(item, 'originalname', item.name)}", name)


def pytest_collection_modifyitems(items: list) -> None:
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(_group(item)))

    def rank(item) -> int:
        g = _group(item)
        return SLOW_GROUPS_FIRST.index(g) if g in SLOW_GROUPS_FIRST else len(SLOW_GROUPS_FIRST)

    items.sort(key=rank)


@pytest.fixture(scope="session")
def bouncing_render_case(tmp_path_factory) -> dict:
    """configs/bouncing_330.yaml rendered with ``rrte simulate`` at ``bench_render_case``'s reduced
    size (800 x 500 px, 48 sub-rays) and extracted, with the figures against its truth.

    test_extract_render's accuracy tests and test_centerline's ``bench_extract`` test read the same
    case, rendered once (~50 s of the bench's 65 s, load ~5); both are in one xdist group.
    """
    from pipeline.measure import centerline

    return centerline.bench_render_case(CONFIGS / "bouncing_330.yaml", tmp_path_factory.mktemp("bouncing_render"))


def _compiled_marker() -> Path:
    """The file that says ``rrte compile`` finished into the current Numba cache folder for this checkout.

    The folder is keyed by the hash of rrte's Numba sources (``pipeline.numba_cache_dir``); inside
    it Numba keeps each source folder's kernels apart by that folder's absolute path, so a second
    checkout of the same sources compiles its own (measured: a copy under /tmp recompiled every
    kernel), and the marker's name carries a hash of the package's path, and the Numba, llvmlite
    and Python versions, whose change also invalidates a cache.
    """
    import hashlib
    from importlib.metadata import version

    import pipeline  # sets NUMBA_CACHE_DIR (a user's own wins)

    where = hashlib.sha1(str(Path(pipeline.__file__).resolve().parent).encode()).hexdigest()[:12]
    tag = f"{where}-numba{version('numba')}-llvmlite{version('llvmlite')}-py{sys.version_info[0]}.{sys.version_info[1]}"
    return Path(os.environ.get("NUMBA_CACHE_DIR") or pipeline.numba_cache_dir()) / f".rrte-compiled-{tag}"


def pytest_sessionstart(session) -> None:
    """Under pytest-xdist, compile the Numba kernels once (``rrte compile``) before the workers start.

    Otherwise, on a fresh clone every worker, and every CLI subprocess the tests start before a
    cache file is written, compiles the same kernels: ~300 s of the suite's wall time there,
    against ~80 s for the two compile processes. Runs only in the controlling process; a
    failure is reported and the tests, which will meet it again, go on. Once it has succeeded
    for a cache folder (:func:`_compiled_marker`) later sessions skip it: loading every kernel
    to find it cached cost the suite's start ~34 s of wall at load 12 (2026-12-22). (Cache files
    deleted by hand behind the marker are compiled again by the tests that need them.)
    """
    config = session.config
    if hasattr(config, "workerinput") or not config.getoption("numprocesses", None):
        return
    tw = config.get_terminal_writer()
    marker = _compiled_marker()
    if marker.exists():
        tw.line(f"rrte compile: Numba kernels already cached in {marker.parent}")
        return
    from pipeline import atomic
    from pipeline.workflow import compile as compile_cmd

    try:
        took = compile_cmd.compile_kernels(progress=lambda line: tw.line(f"rrte compile: {line}"))
        tw.line(f"rrte compile: Numba kernels cached ({', '.join(f'{k} {v:.0f} s' for k, v in took.items())})")
        atomic.write_text(marker, "rrte compile finished for this cache folder\n")
    except Exception as exc:  # the tests that use the failing stage report it properly
        tw.line(f"rrte compile failed ({exc.__class__.__name__}: {exc}); the tests compile as they go", red=True)
