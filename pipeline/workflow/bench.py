"""``rrte bench NAME --json``: measure a hot path side by side with the baseline a user would
otherwise pick, in one run, and print one JSON object of measured figures.

Benches: ``tracer`` (Numba RK4/DP45 vs scipy ``solve_ivp`` DOP853 on the seed's equations, and the
exact invariant solver), ``extract``, ``infer`` (provided by their stages once built).
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import platform
import time
from typing import Callable

import numba
import numpy as np
from scipy.integrate import solve_ivp
from scipy.interpolate import CubicSpline

from .. import __version__, config
from ..errors import NotBuiltError
from ..optics import scene as sc
from ..optics import tracer as tr
from ..physics import medium as md

DEFAULT_CONFIG = str(config.DEFAULT_CONFIG)


def _best_time(fn: Callable[[], object], repeat: int = 5, min_time: float = 0.2) -> float:
    """Smallest wall time of one call, over ``repeat`` rounds of enough calls to last min_time."""
    fn()
    t0 = time.perf_counter()
    fn()
    once = max(time.perf_counter() - t0, 1e-7)
    number = max(1, int(min_time / once))
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - t0) / number)
    return best


def _sucrose_liquid(cfg: dict) -> tuple[md.Medium, CubicSpline]:
    from ..physics import diffusion

    H = cfg["tank"]["liquid_height"]
    z = np.linspace(0.0, H, cfg["medium"]["grid_nodes"])
    n = diffusion.index_profile(z, cfg["medium"], H)
    return md.stratified(z, n, clamped=True), CubicSpline(z, n, bc_type="clamped")


def _scipy_ray(spline: CubicSpline, x0, d0, length, rtol):
    """What a user would write: the seed's omega form with NumPy/SciPy, solved by DOP853."""
    dspline = spline.derivative()

    def rhs(s, y):
        n = spline(y[2])
        g = np.array([0.0, 0.0, dspline(y[2])])
        w = y[3:]
        return np.concatenate([w, (g - w.dot(g) * w) / n])

    sol = solve_ivp(rhs, (0.0, length), np.r_[x0, d0], method="DOP853", rtol=rtol, atol=rtol * 1e-2)
    return sol.y[:3, -1]


def bench_tracer(config_path: str = DEFAULT_CONFIG, target_error: float = 1e-9) -> dict:
    """Figures of the curved-ray tracer on the analytic sucrose profile of the default config."""
    cfg = config.load(config_path)
    liquid, spline = _sucrose_liquid(cfg)
    out: dict = {"config": os.path.basename(config_path), "target_error_m": target_error}

    # 1. raw RK4 throughput through the whole tank (interfaces included), one core, then all cores
    scene = sc.tank_scene(cfg, liquid=liquid)
    zs = np.linspace(0.02, 0.045, 64)
    org = np.array([[-0.05, 0.05, z] for z in zs])
    st = tr.TraceSettings(method="rk4", step=1e-4, max_length=1.0)
    tr.trace_many(scene, org[:2], [1.0, 0.0, 0.0], st)  # compile
    threads = numba.get_num_threads()
    for label, nthreads in (("1core", 1), ("all_cores", threads)):
        numba.set_num_threads(nthreads)
        t0 = time.perf_counter()
        res = tr.trace_many(scene, org, [1.0, 0.0, 0.0], st)
        dt = time.perf_counter() - t0
        out[f"rk4_steps_per_s_{label}"] = float(res["steps"].sum() / dt)
    numba.set_num_threads(threads)
    out["threads"] = threads

    # 2. same ray, same final-position error: ours vs solve_ivp(DOP853) on the seed's equations
    ray_scene = sc.single_medium_scene(liquid, 2.0)
    # the laser's first leg: from the wall at 3.3 cm down through the steep part of the gradient
    x0 = np.array([0.0, 0.05, 0.033])
    d0 = np.array([1.0, 0.0, 0.0])
    L = 0.12
    exact = tr.trace(ray_scene, x0, d0, tr.TraceSettings(max_length=L, rtol=1e-14, atol=1e-16)).points[-1]

    def ours(method, tol):
        kw = dict(step=tol) if method == "rk4" else dict(rtol=tol, atol=tol * 1e-2, step=1e-3)
        s = tr.TraceSettings(method=method, max_length=L, max_points=2, **kw)
        opts = s.options(False)
        boxes, bm, kinds, pars, tab, off, sigt = ray_scene.packed()
        buf = [np.empty((1, 3)), np.empty((1, 3))] + [np.empty(1) for _ in range(5)]
        ev = np.zeros((4, tr.EV_FIELDS))
        rng = np.zeros(1, np.uint64)

        def run():
            tr.trace_one(x0, d0, 0, 1.0, 0.0, 0.0, 0.0, boxes, bm, kinds, pars, tab, off, sigt, opts,
                         rng, *buf, ev)
            return buf[0][0].copy()
        return run

    def loosest(make, tols):
        for tol in tols:  # from loose to tight: the first that meets the target
            f = make(tol)
            err = float(np.linalg.norm(f() - exact))
            if err <= target_error:
                return f, tol, err
        raise RuntimeError("no tolerance reached the target error")

    tols = [10.0 ** (-k / 2) for k in range(8, 29)]
    f_dp, tol_dp, err_dp = loosest(lambda t: ours("dp45", t), tols)
    f_rk, h_rk, err_rk = loosest(lambda h: ours("rk4", h), [1e-2 / 2 ** k for k in range(14)])
    f_sp, tol_sp, err_sp = loosest(lambda t: (lambda: _scipy_ray(spline, x0, d0, L, t)), tols)
    t_dp, t_rk = _best_time(f_dp), _best_time(f_rk)
    t_sp = _best_time(f_sp, repeat=3)
    out.update(
        ray_length_m=L,
        seconds_dp45=t_dp, dp45_rtol=tol_dp, dp45_error_m=err_dp,
        seconds_rk4=t_rk, rk4_step=h_rk, rk4_error_m=err_rk,
        seconds_solve_ivp_dop853=t_sp, solve_ivp_rtol=tol_sp, solve_ivp_error_m=err_sp,
        ratio_vs_solve_ivp=t_sp / min(t_dp, t_rk),
        ratio_dp45_vs_solve_ivp=t_sp / t_dp,
        ratio_rk4_vs_solve_ivp=t_sp / t_rk,
    )

    # 3. the exact invariant solver on the same ray (quadrature of n cos(elevation) = const)
    from ..optics import stratified

    def inv():
        p = stratified.trace_stratified(ray_scene, x0, d0, max_length=L, error_estimate=False)
        return p.point_at(p.length)

    # one ray, one Python call: what a user tracing a single ray pays (call overhead included)
    t_inv1 = _best_time(inv)
    out["seconds_invariant_single_call"] = t_inv1
    out["invariant_error_m"] = float(np.linalg.norm(inv() - exact))
    out["invariant_single_call_ratio_vs_solve_ivp"] = t_sp / t_inv1
    # many rays at once (sub-rays of a beam, a sweep): a fan of heights within +-1 mm of the
    # bench ray, traced in parallel by trace_stratified_many; the figure is time per ray.
    nfan = 256
    fan = np.repeat(x0[None, :], nfan, axis=0)
    fan[:, 2] += np.linspace(-1e-3, 1e-3, nfan)

    def inv_many():
        return stratified.trace_stratified_many(ray_scene, fan, d0, max_length=L).end

    t_many = _best_time(inv_many) / nfan
    # the same batch on one core: the like-for-like figure against single-threaded solve_ivp
    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        t_many_1 = _best_time(inv_many) / nfan
    finally:
        numba.set_num_threads(threads)
    # solve_ivp is timed on rays of the same fan at the tolerance that met the target on the bench
    # ray (each starts horizontal 1 mm or less from it through the same gradient, so its cost per
    # ray is the same within noise; the mean over a few of them is the fair baseline)
    sp_rays = fan[[0, nfan // 3, 2 * nfan // 3, nfan - 1]]
    t_sp_fan = float(np.mean([_best_time(lambda r=r: _scipy_ray(spline, r, d0, L, tol_sp), repeat=3)
                              for r in sp_rays]))
    mid = int(np.argmin(np.abs(fan[:, 2] - x0[2])))
    out.update(
        seconds_invariant=t_many,
        invariant_batch_rays=nfan,
        invariant_batch_threads=numba.get_num_threads(),
        seconds_solve_ivp_dop853_fan_mean=t_sp_fan,
        invariant_ratio_vs_solve_ivp=t_sp_fan / t_many,
        seconds_invariant_1core=t_many_1,
        invariant_ratio_vs_solve_ivp_1core=t_sp_fan / t_many_1,
        # the batch traces the same paths as single calls (same kernel): checked on one fan ray
        invariant_batch_vs_single_m=float(np.linalg.norm(
            stratified.trace_stratified_many(ray_scene, fan[mid], d0, max_length=L).end[0]
            - stratified.trace_stratified(ray_scene, fan[mid], d0, max_length=L,
                                          error_estimate=False).point_at(L))),
    )
    out["invariant_bouncing_path"] = stratified.bench_invariant()

    # 4. accuracy on a closed-form medium (n0 sech(alpha z), 0.5 m of path, tightest setting)
    n0, alpha, th = 1.45, 20.0, 0.3
    S = sc.single_medium_scene(md.sech(n0, alpha), 2.0)
    beta = n0 * np.cos(th)
    k = np.sqrt(n0**2 - beta**2) / beta

    def sech_err(settings):
        p = tr.trace(S, np.zeros(3), [np.cos(th), 0, np.sin(th)], settings)
        t = p.t[-1]
        ex = np.array([beta * t, 0.0, np.arcsinh(k * np.sin(alpha * beta * t)) / alpha])
        return float(np.linalg.norm(p.points[-1] - ex))

    out["final_position_error_m"] = sech_err(tr.TraceSettings(max_length=0.5, rtol=1e-14, atol=1e-16))
    hs = np.array([4e-3, 2e-3, 1e-3, 5e-4])
    errs = [sech_err(tr.TraceSettings(method="rk4", step=h, max_length=0.5)) for h in hs]
    out["convergence_order"] = float(np.polyfit(np.log(hs), np.log(errs), 1)[0])
    out["convergence_errors_m"] = errs
    return out


BENCHES: dict[str, tuple[str, str]] = {
    "tracer": ("pipeline.workflow.bench", "bench_tracer"),
    "extract": ("pipeline.measure.centerline", "bench_extract"),
    "infer": ("pipeline.workflow.bench", "bench_infer"),
    "render": ("pipeline.render.render", "bench_render"),
    "reliability": ("pipeline.workflow.reliability", "bench_reliability"),
    "bos": ("pipeline.render.bos", "bench_bos"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("name", choices=sorted(BENCHES), help="which hot path to measure")
    parser.add_argument("--json", action="store_true", help="print one JSON object (the default output)")
    parser.add_argument("-o", "--output", help="also write the JSON here")
    parser.add_argument("--draws", type=int, default=None,
                        help="infer: draws of the camera simulation-based calibration (default 30)")


def command(args: argparse.Namespace) -> int:
    module, func = BENCHES[args.name]
    try:
        fn = getattr(importlib.import_module(module), func)
    except (ModuleNotFoundError, AttributeError):
        raise NotBuiltError(f"bench {args.name}: its stage is not built yet.") from None
    res = fn(camera_draws=args.draws) if args.name == "infer" and args.draws is not None else fn()
    res = {"bench": args.name, "rrte": __version__, "machine": platform.machine(),
           "cpus": os.cpu_count(), **res}
    text = json.dumps(res, indent=None if args.json else 1, default=float)
    print(text)
    if args.output:
        from ..atomic import write_text
        write_text(args.output, text + "\n")
    return 0


def _sbc_one(args) -> tuple[float, float, float, float, int, float, float]:
    """One simulation-based-calibration draw with the physical forward model: (true ln D, MAP ln D,
    Laplace sd of ln D, seconds, evaluations, log error of the estimated correlation length and of
    the estimated error scale; NaN when not estimated).

    ``args`` is ``(seed, config path, sigma_px, plugin)``. Without ``plugin``: independent noise of
    ``sigma_px``, reported exactly, independent-points likelihood. With it, the noise handling of ``rrte fit``'s defaults is tested instead: the
    noise is an Ornstein-Uhlenbeck process along the beam with a correlation length drawn
    log-uniform in 2-20 px, its standard errors are reported wrong by a factor ``k`` drawn
    log-uniform in 1/2-2, and :func:`pipeline.infer.fit.fit_with_correlation` estimates both."""
    seed, config_path, sigma_px, plugin = args
    from ..infer import fit as fitmod
    from ..infer import forward
    from ..infer.likelihood import CenterlineData, Likelihood, LogPosterior
    from ..infer.priors import ParameterSet
    from ..infer.toy_curves import ar1_noise

    cfg = config.load(config_path)
    fm = forward.build_forward_model(cfg)
    params = ParameterSet.from_config(_SBC_PRIORS)
    rng = np.random.default_rng(seed)
    x_true = params.sample_prior(1, rng)[0]
    truth = params.to_dict(x_true)
    curve = fm(truth, 0)
    if plugin:
        lam = math.exp(rng.uniform(math.log(2.0), math.log(20.0)))
        k = math.exp(rng.uniform(-math.log(2.0), math.log(2.0)))
        s_true = np.r_[0.0, np.cumsum(np.hypot(*np.diff(curve, axis=0).T))]
        rho = np.exp(-np.diff(s_true) / lam)  # Ornstein-Uhlenbeck along the beam
        obs = curve + k * sigma_px * np.column_stack([ar1_noise(len(s_true), rho, rng),
                                                      ar1_noise(len(s_true), rho, rng)])
        like_kw = {"correlation": "ar1", "corr_length_px": None, "sigma_scale": None}
    else:
        obs = curve + rng.normal(0.0, sigma_px, curve.shape)
        like_kw = {"correlation": "none"}
    s = np.r_[0.0, np.cumsum(np.hypot(*np.diff(obs, axis=0).T))]
    data = CenterlineData(obs, np.full(len(obs), sigma_px), s, f"sbc{seed}")
    like = Likelihood([data], fm, **like_kw)
    t0 = time.perf_counter()
    kw = dict(n_starts=1, maxeval=1500, seed=seed)
    res = (fitmod.fit_with_correlation(like, params, **kw) if plugin else
           fitmod.fit_map(LogPosterior(params, like), params, **kw))
    dt = time.perf_counter() - t0
    noise = ((math.log(like.corr_length_px[0] / lam), math.log(like.sigma_scale[0] / k)) if plugin
             else (math.nan, math.nan))
    if not res.converged or res.laplace_sd is None:
        return float(np.log(truth["D"])), np.nan, np.nan, dt, res.evaluations["total"], *noise
    return (float(np.log(truth["D"])), float(np.log(res.estimates["D"])), float(res.laplace_sd["D"]), dt,
            res.evaluations["total"], *noise)


def _coverage(rows: list) -> dict:
    """Coverage of the MAP +- Laplace intervals of ln D over the rows of :func:`_sbc_one`."""
    from scipy.stats import norm

    r = np.array(rows, float)
    ok = np.isfinite(r[:, 1])
    z = (r[ok, 1] - r[ok, 0]) / r[ok, 2]
    return {"sbc_datasets": len(r), "sbc_converged": int(ok.sum()),
            "sbc_map_fit_s": float(np.median(r[:, 3])), "sbc_map_fit_evaluations": float(np.median(r[:, 4])),
            "sbc_d_rel_error": float(np.median(np.abs(np.expm1(r[ok, 1] - r[ok, 0])))),
            "coverage_68": float(np.mean(np.abs(z) < norm.ppf(0.84))),
            "coverage_95": float(np.mean(np.abs(z) < norm.ppf(0.975)))}


# priors of the simulation-based calibration; s_extra is fixed so the likelihood is the model
_SBC_PRIORS = {
    "D": {"prior": "loguniform", "lower": 2e-10, "upper": 1e-9, "scale": "log", "unit": "m^2/s"},
    "laser_dz": {"prior": "normal", "mu": 0.0, "sigma": 5e-4, "lower": -3e-3, "upper": 3e-3, "unit": "m"},
    "laser_tilt": {"prior": "normal", "mu": 0.0, "sigma": 2e-3, "lower": -1e-2, "upper": 1e-2, "unit": "rad"},
    "s_extra_px": {"prior": "uniform", "lower": 0.0, "upper": 1.0, "fixed": 0.0},
}


def bench_one_photo(workers: int | None = None, sigma0_free: bool = False) -> dict:
    """The user's path for one photo, timed: the committed photo-like render
    ``data_synthetic/bouncing_series/photo_0.jpg`` extracted, then ``rrte fit`` and ``rrte sample``
    with the CLI defaults (the experiment's own optimizer and sampler settings removed).

    One photo fixes only D t + sigma0^2 / 2 (DESIGN.md "Physics"). By default sigma0 is fixed at
    its true value, as the time series' bench did before issue 17; with ``sigma0_free`` it keeps
    the experiment's prior, as a user with one photo must, and the sampler moves along that
    combination (:func:`pipeline.infer.identified.sampler_parameters`, as ``rrte sample`` does).
    ``n_tau`` is the chain's length after burn-in in units of its largest tau.
    """
    import copy
    import tempfile
    from pathlib import Path

    import yaml

    from ..infer import fit as fitmod
    from ..infer import sample as samplemod
    from ..infer.identified import identified_from_fit, identified_summary, mixing_length_sq, sampler_parameters
    from ..infer.likelihood import LogPosterior
    from ..measure import centerline

    data = config.ROOT / "data_synthetic" / "bouncing_series"
    truth = json.loads((data / "truth.json").read_text())
    one = copy.deepcopy(config.read_yaml(data / "experiment.yaml")[0])
    one["fit"]["times"] = one["fit"]["times"][:1]
    if not sigma0_free:
        one["fit"]["parameters"]["sigma0"]["fixed"] = truth["parameters"]["sigma0"]
    for section in ("optimizer", "sampler"):
        one["fit"].pop(section, None)
    with tempfile.TemporaryDirectory() as tmp:
        cfg_path = Path(tmp) / "one_photo.yaml"
        cfg_path.write_text(yaml.safe_dump(one))
        csv = Path(tmp) / "photo_0.csv"
        centerline.extract_file(data / "photo_0.jpg", config.load(cfg_path), csv)
        _, fs, params, like = fitmod.build_problem([csv], cfg_path)
        like.residuals(params.to_dict(params.from_unit(np.full(params.ndim, 0.5))), 0)  # JIT warm-up, not timed
        res = fitmod.fit_with_correlation(like, params, **fitmod.optimizer_kwargs(fs))
        times = one["fit"]["times"]
        coords = sampler_parameters(params, times)
        start = np.asarray(res.theta)
        cov = None if res.laplace_cov is None else np.asarray(res.laplace_cov)
        if coords is params:
            sd = None if cov is None else np.sqrt(np.diag(cov))
        else:
            sd = None if cov is None else np.sqrt(np.diag(coords.cov_from_base(start, cov)))
            start = coords.from_base(start)
        sm = fs["sampler"]
        workers = workers or os.cpu_count() or 1
        t0 = time.perf_counter()
        post = samplemod.sample_posterior(
            LogPosterior(coords, like), coords, start, nwalkers=sm["nwalkers"],
            max_steps=sm["max_steps"], check_every=sm["check_every"], target_tau=sm["target_tau"],
            tau_rtol=sm["tau_rtol"], progress=False, pool=workers if workers > 1 else None, seed=sm["seed"],
            start_sd=sd)
        t_post = time.perf_counter() - t0
    s = post.summary
    d_true = truth["parameters"]["D"]
    dq = s["parameters"]["D"]
    tau_true = float(mixing_length_sq(d_true, truth["parameters"]["sigma0"], times[0]))
    ident = identified_summary(samplemod.sample_values(post.samples, params), times)
    fit_ident = identified_from_fit(np.asarray(res.theta), params, times,
                                    fitmod.identified_laplace_sd(res, params, like, times))
    return {
        "data": "data_synthetic/bouncing_series/photo_0.jpg (sigma0 "
                + ("free, its prior 0.2-8 mm)" if sigma0_free else "fixed at its true value)"),
        "n_points": len(like.datasets[0]), "free_parameters": params.names,
        "sampler_coordinates": coords.coordinates if coords is not params else None,
        "map_fit_s": res.time_s, "map_evaluations": res.evaluations["total"], "map_converged": res.converged,
        "map_warnings": res.extra.get("warnings", []),
        "map_d_rel_error": abs(res.last_point["D"] / d_true - 1.0),
        "posterior_s": t_post, "posterior_workers": workers, "posterior_converged": s["converged"],
        "posterior_steps": s["n_steps"], "nwalkers": s["nwalkers"], "tau_max": s["tau_max"],
        "n_tau": (s["n_steps"] - s["burn_in"]) / s["tau_max"] if s["tau_max"] else None,
        "n_eff_min": s["n_eff_min"], "d_true": d_true, "d_median": dq["median"],
        "d_rel_error": abs(dq["median"] / d_true - 1.0), "d_ci95": dq.get("ci95"),
        "d_ci95_contains_truth": bool(dq["ci95"][0] <= d_true <= dq["ci95"][1]) if dq.get("ci95") else None,
        "identified_true": tau_true, "identified": ident, "identified_fit": fit_ident,
        "identified_rel_error": abs(ident["median"] / tau_true - 1.0),
        "identified_q95_contains_truth": bool(ident["q95"][0] <= tau_true <= ident["q95"][1]),
    }


def bench_infer(config_path: str = DEFAULT_CONFIG, n_sbc: int = 100, sigma_px: float = 0.3,
                toy: bool = True, camera_draws: int = 30) -> dict:
    """Inference figures with the physical forward model (forward evaluation, MAP fit, a
    simulation-based calibration of the MAP + Laplace intervals of D over ``n_sbc`` prior draws,
    and the same with ``rrte fit``'s default noise estimation under ``plugin``: :func:`_sbc_one`),
    the calibration of the posterior of D with the camera measured the user's way over
    ``camera_draws`` draws (``camera_sbc_*``: :mod:`pipeline.workflow.camera_sbc`), beside the
    toy-model posterior calibration of ``pipeline.infer.sample.bench_infer``."""
    from concurrent.futures import ProcessPoolExecutor

    from ..infer import forward
    from ..infer.sample import bench_infer as toy_bench

    cfg = config.load(config_path)
    fm = forward.build_forward_model(cfg)
    fm({}, 0)
    out: dict = {"forward_model": "physical (stratified solver + refracted projection)",
                 "forward_eval_us": _best_time(lambda: fm({}, 0)) * 1e6}
    with ProcessPoolExecutor(max_workers=os.cpu_count() or 1) as ex:
        rows = list(ex.map(_sbc_one, [(s, config_path, sigma_px, False) for s in range(n_sbc)]))
        plugin = list(ex.map(_sbc_one, [(s, config_path, sigma_px, True) for s in range(n_sbc)]))
    one = bench_one_photo()
    out.update({k: one[k] for k in ("map_fit_s", "posterior_s", "tau_max", "n_eff_min", "d_rel_error")})
    out["one_photo"] = one
    # one photo with sigma0 free, as a user has it (issue 17): bar 50 tau in <= 60 s on 2 cores
    free = bench_one_photo(sigma0_free=True)
    out.update(single_photo_posterior_s=free["posterior_s"], single_photo_n_tau=free["n_tau"])
    out["one_photo_sigma0_free"] = free
    out.update(_coverage(rows), sbc_noise_px=sigma_px,
               interval="MAP +- Laplace sd of ln D (posterior sampling per dataset is too slow for 100 draws)")
    noise = np.array(plugin, float)[:, 5:]
    out["plugin"] = {**_coverage(plugin), "noise": "OU, correlation length 2-20 px, errors misreported by 1/2-2x",
                     "median_abs_log_error_corr_length": float(np.nanmedian(np.abs(noise[:, 0]))),
                     "median_abs_log_error_sigma_scale": float(np.nanmedian(np.abs(noise[:, 1])))}
    if camera_draws:
        from .camera_sbc import bench_camera_sbc
        out.update(bench_camera_sbc(camera_draws))
    if toy:
        out["toy"] = toy_bench()
    return out
