"""``rrte compile``: compile the Numba kernels into their on-disk cache before parallel work.

Every kernel is compiled with ``cache=True``, so a machine compiles it once. But on a fresh
machine, processes that start together (the jobs of a Snakemake sweep, pytest-xdist workers,
cluster jobs on a shared file system) each compile the same kernels before any of them has
written the cache: the forward model alone takes ~45 s of one core, the laser path ~45 s,
rendering and extraction ~20 s each. ``rrte compile`` runs small cases through every stage,
spread over a few processes, so that the work that follows only loads the cache.

Each task exercises a stage through its public entry point (the same code paths as the CLI), on
the default config with a tiny camera, in a temporary directory that is removed afterwards.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Callable

import numpy as np

from .. import config

DEFAULT_CONFIG = config.DEFAULT_CONFIG


def _cli(*argv: str) -> None:
    import contextlib
    import io

    from .. import cli

    with contextlib.redirect_stdout(io.StringIO()):
        code = cli.main(list(argv))
    if code != 0:
        raise RuntimeError(f"rrte compile: 'rrte {' '.join(argv)}' exited with {code}")


def _trace_and_render(tmp: Path) -> None:
    """The laser path (ODE tracer, interfaces, every Fresnel branch), a 320 x 200 render and the
    extraction of its photo."""
    import yaml

    _cli("trace", str(DEFAULT_CONFIG), "-o", str(tmp / "path.csv"))
    raw, _ = config.read_yaml(DEFAULT_CONFIG)
    raw["camera"] = {"width": 320, "height": 200, "fx": 375.0}
    raw["render"] = {"sub_rays": 4}
    (tmp / "tiny.yaml").write_text(yaml.safe_dump(raw))
    _cli("simulate", str(tmp / "tiny.yaml"), "-o", str(tmp / "tiny.exr"), "--photo", str(tmp / "tiny.jpg"), "--quiet")
    _cli("extract", str(tmp / "tiny.jpg"), "-c", str(tmp / "tiny.yaml"), "-o", str(tmp / "tiny.csv"))


def _forward(tmp: Path) -> None:
    """The fitting forward model, the likelihood's kernels and the batch stratified tracer."""
    from ..infer import forward
    from ..infer.likelihood import CenterlineData, Likelihood

    fm = forward.build_forward_model(config.load(DEFAULT_CONFIG))
    curve = fm({}, 0)
    s = np.r_[0.0, np.cumsum(np.hypot(*np.diff(curve, axis=0).T))]
    data = CenterlineData(curve + 0.1, np.full(len(curve), 0.3), s)
    for noise in ("gaussian", "student_t"):
        Likelihood([data], fm, noise=noise, corr_length_px=5.0)({})
    _stratified_batch()


def _stratified_batch() -> None:
    """The parallel kernel of ``trace_stratified_many`` (one ray, points and error estimate).

    No stage calls it yet, but its compile (~70 s of one core, cold) is the longest of the test
    suite's own; the forward model's group finishes first, so it costs ``rrte compile`` little here.
    Every argument has the one Numba type the wrapper passes (C-contiguous float64 rows, an
    (N, M) ``s_out``), so this one signature is the only one ever compiled.
    """
    from ..optics import scene as sc
    from ..optics import stratified
    from ..physics import medium as md

    z = np.linspace(0.0, 0.1, 65)
    liquid = md.stratified(z, 1.38 + 0.05 * np.tanh((0.05 - z) / 0.01), clamped=True)
    stratified.trace_stratified_many(sc.single_medium_scene(liquid, 1.0), [0.0, 0.0, 0.06], [1.0, 0.0, -0.1],
                                     s_out=[0.0, 0.1], max_length=0.2, error_estimate=True)


#: name -> task; each runs in its own process (roughly a minute of compiling each on a fresh machine)
TASKS: dict[str, Callable[[Path], None]] = {"trace, render, extract": _trace_and_render, "forward model": _forward}


def _run(name: str) -> tuple[str, float]:
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="rrte-compile-") as tmp:
        TASKS[name](Path(tmp))
    return name, time.perf_counter() - t0


def compile_kernels(workers: int | None = None,
                    progress: Callable[[str], None] | None = None) -> dict[str, float]:
    """Run every task of :data:`TASKS`, in parallel processes; returns the seconds each took.

    Parameters
    ----------
    workers : int, optional
        Processes to use (default: one per task).
    progress : callable, optional
        Called with a line of text when the tasks start and as each one finishes (which kernel
        group, how long it took, how many are left).
    """
    say = progress or (lambda line: None)
    took: dict[str, float] = {}
    with ProcessPoolExecutor(max_workers=workers or len(TASKS)) as ex:
        futures = [ex.submit(_run, name) for name in TASKS]
        say(f"compiling {len(TASKS)} kernel groups ({'; '.join(TASKS)}), a minute or two each on a fresh machine")
        for fut in as_completed(futures):
            name, seconds = fut.result()
            took[name] = seconds
            say(f"{name}: cached in {seconds:.1f} s ({len(TASKS) - len(took)} of {len(TASKS)} left)")
    return {name: took[name] for name in TASKS}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--workers", type=int, default=None, help="processes (default: one per task)")


def command(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    compile_kernels(args.workers, progress=lambda line: print(f"rrte compile: {line}", flush=True))
    print(f"rrte compile: kernels cached in {time.perf_counter() - t0:.1f} s")
    return 0
