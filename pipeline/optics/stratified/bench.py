"""``bench_invariant``: the exact solver timed on the paper's bouncing beam (``rrte bench tracer``)."""

from __future__ import annotations

import time

import numpy as np

from ...physics import medium as md
from .path import trace_stratified


def _bench_scene():
    """The paper's bouncing beam (configs/bouncing_330.yaml) with its sucrose profile."""

    from ... import config
    from .. import scene as sc

    cfg = config.load(config.DEFAULT_CONFIG)
    try:
        liquid = md.liquid_from_config(cfg)
        profile = cfg["medium"]["model"]
    except ImportError:  # the diffusion module is not available: an erf-shaped stand-in
        from scipy.special import erfc

        H = cfg["tank"]["liquid_height"]
        z = np.linspace(0.0, H, cfg["medium"]["grid_nodes"])
        liquid = md.stratified(z, 1.333 + 0.109 * 0.5 * erfc((z - 0.03) / 0.0095), clamped=True)
        profile = "erf-stand-in"
    return cfg, sc.tank_scene(cfg, liquid=liquid), profile


def bench_invariant(points: int = 500, repeats: int = 200) -> dict:
    """Time the exact solver on the paper's bouncing beam (configs/bouncing_330.yaml): one trace
    of the whole path through the tank plus ``points`` samples uniform in arc length.

    The forward-model figure is without the quadrature error estimate (``error_estimate=False``,
    what a fit calls); the traced path is the same to the last bit with it.

    Returns
    -------
    dict
        ``invariant_seconds_per_path`` (trace + sampling, best of ``repeats`` after JIT
        warm-up), ``invariant_trace_seconds``, ``invariant_sample_seconds``,
        ``invariant_seconds_per_path_with_error_estimate``, ``invariant_points``,
        ``invariant_path_length_m``, ``invariant_events``, ``invariant_legs_evaluated``,
        ``invariant_panels``, ``invariant_error_estimate_m``, ``invariant_profile``.
    """
    cfg, scene, profile = _bench_scene()
    o = np.asarray(cfg["laser"]["position"], float)
    d = np.asarray(cfg["laser"]["direction"], float)
    fs = cfg["laser"]["polarization_s"]
    path = trace_stratified(scene, o, d, frac_s=fs, error_estimate=False)
    path.sample(points)
    checked = trace_stratified(scene, o, d, frac_s=fs, error_estimate=True)
    best = {"total": np.inf, "trace": np.inf, "sample": np.inf, "total_err": np.inf}
    for _ in range(repeats):
        t0 = time.perf_counter()
        path = trace_stratified(scene, o, d, frac_s=fs, error_estimate=False)
        t1 = time.perf_counter()
        path.sample(points)
        t2 = time.perf_counter()
        trace_stratified(scene, o, d, frac_s=fs, error_estimate=True).sample(points)
        t3 = time.perf_counter()
        best["total"] = min(best["total"], t2 - t0)
        best["trace"] = min(best["trace"], t1 - t0)
        best["sample"] = min(best["sample"], t2 - t1)
        best["total_err"] = min(best["total_err"], t3 - t2)
    return {
        "invariant_seconds_per_path": best["total"],
        "invariant_trace_seconds": best["trace"],
        "invariant_sample_seconds": best["sample"],
        "invariant_seconds_per_path_with_error_estimate": best["total_err"],
        "invariant_points": int(points),
        "invariant_path_length_m": path.length,
        "invariant_events": int(len(path.events)),
        "invariant_legs_evaluated": int(path.legs_evaluated),
        "invariant_panels": int(path.n_panels),
        "invariant_error_estimate_m": checked.error_estimate,
        "invariant_profile": profile,
    }
