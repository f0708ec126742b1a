"""Posterior sampling with emcee, the ``rrte sample`` command, and ``bench_infer`` (issue 5).

Practice (REFERENCES.md 5, [emcee]): walkers start in a small ball around the MAP (a tenth of the
Laplace standard deviation when the fit has a Hessian, else 1e-4 of the prior box); every
``check_every`` steps the integrated autocorrelation time tau is estimated per walker and averaged
(``emcee.autocorr.integrated_time`` on the whole ensemble); the run stops when the chain is longer
than ``target_tau`` (50) times the largest tau and every tau changed by less than 1 % since the
last check, or at ``max_steps``, which is then reported (``cap_hit``) and the result is flagged as
not converged. The chain lives in a :class:`pipeline.infer.chain.Chain` (emcee's HDF5 layout):
rerunning with the same file continues the chain (and its random state) where it stopped, so an
interrupted run loses at most the steps since its last checkpoint and a resumed run reaches the
same total, and the same chain, as an uninterrupted one.

The chain file is only ever replaced whole (atomic checkpoints), locked while a sampler writes
it, and continued only if its provenance (config, centerlines, fit) matches; the JSON summary is
written atomically.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import multiprocessing
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import emcee
import numpy as np

from ..atomic import check_writable
from ..errors import InputError
from ..physics import index_table
from . import chain as chain_mod
from .fit import _json_safe, write_json
from .priors import ParameterSet
from .progress import ProgressLog

QUANTILES = (2.5, 16.0, 50.0, 84.0, 97.5)


def integrated_time(chain: np.ndarray) -> np.ndarray:
    """Integrated autocorrelation time per parameter of an ensemble chain ``(steps, walkers, ndim)``.

    emcee's estimator (Sokal window, c = 5) with the autocorrelation function averaged over walkers;
    ``tol=0`` because the 50-tau criterion is applied by the caller.
    """
    if chain.shape[0] < 4:
        return np.full(chain.shape[2], np.inf)
    return np.asarray(emcee.autocorr.integrated_time(chain, c=5, tol=0, quiet=True), float)


def _ball(logpost: Callable, params: ParameterSet, start: np.ndarray, nwalkers: int, sd: np.ndarray | None,
          rng: np.random.Generator) -> np.ndarray:
    """Initial walkers: ``start + scale * N(0, 1)`` inside the bounds with a finite log posterior."""
    width = params.upper - params.lower
    scale = 0.1 * np.asarray(sd, float) if sd is not None else 1e-4 * width
    scale = np.where(np.isfinite(scale) & (scale > 0), np.minimum(scale, 1e-2 * width), 1e-4 * width)
    out = np.empty((nwalkers, params.ndim))
    for k in range(nwalkers):
        for _ in range(1000):
            p = start + scale * rng.standard_normal(params.ndim)
            # reflect into the box (a MAP on a bound is common for scatter terms)
            p = np.where(p < params.lower, 2 * params.lower - p, p)
            p = np.where(p > params.upper, 2 * params.upper - p, p)
            if params.in_bounds(p) and math.isfinite(logpost(p)):
                out[k] = p
                break
        else:
            raise InputError("sample: no finite log posterior near the starting point; fit first or widen the bounds.")
    return out


def default_walkers(nwalkers: int | None, ndim: int) -> int:
    """The walker count: ``nwalkers`` if given, else ``max(32, 4 ndim)``."""
    return int(nwalkers or max(32, 4 * ndim))


def _moves(name: str):
    if name == "de":
        return [(emcee.moves.DEMove(), 0.8), (emcee.moves.DESnookerMove(), 0.2)]
    if name == "stretch":
        return emcee.moves.StretchMove()
    raise InputError(f"fit.sampler.moves = {name!r} must be one of de, stretch.")


@dataclass
class Posterior:
    """Result of :func:`sample_posterior`: the JSON summary and the flat physical samples."""

    summary: dict[str, Any]
    samples: np.ndarray  # (n, ndim) physical values of the free parameters after burn-in and thinning
    names: list[str]

    def write_json(self, path: str | Path) -> None:
        """Write the summary atomically."""
        write_json(path, self.summary)


def sample_values(samples: np.ndarray, params: ParameterSet) -> dict[str, np.ndarray]:
    """Physical samples ``(n, ndim)`` of the free parameters by name, fixed parameters included."""
    out = {p.name: samples[:, i] for i, p in enumerate(params.free)}
    for p in params.parameters:
        if p.fixed is not None:
            out[p.name] = np.full(len(samples), p.fixed)
    return out


def _interval_summary(x: np.ndarray) -> dict[str, Any]:
    q = np.percentile(x, QUANTILES)
    return {"median": q[2], "ci68": [q[1], q[3]], "ci95": [q[0], q[4]], "mean": float(np.mean(x)), "sd": float(np.std(x))}


_WORKER_LOGPOST: Callable[[np.ndarray], float] | None = None


def _set_worker_logpost(fn: Callable[[np.ndarray], float]) -> None:
    global _WORKER_LOGPOST
    _WORKER_LOGPOST = fn


def _worker_logpost(theta: np.ndarray) -> float:
    """The log posterior a forked pool worker was started with (``_set_worker_logpost``)."""
    return _WORKER_LOGPOST(theta)


class _EvenPool:
    """``map`` in one chunk a worker: emcee maps half the walkers at a time, and the default
    chunks (a quarter of that per worker) spend more time in inter-process messages."""

    def __init__(self, pool: Any, workers: int):
        self.pool = pool
        self.workers = workers

    def map(self, fn: Callable, items: Any) -> list:
        items = list(items)
        return self.pool.map(fn, items, chunksize=max(1, math.ceil(len(items) / self.workers)))


def sample_posterior(logpost: Callable[[np.ndarray], float], params: ParameterSet, start: np.ndarray, *,
                     nwalkers: int | None = None, backend_path: str | Path | chain_mod.Chain | None = None, max_steps: int = 20000,
                     check_every: int = 100, target_tau: float = 50.0, progress: bool = True,
                     pool: Any = None, seed: int = 0, start_sd: np.ndarray | None = None,
                     derived: Callable[[Mapping[str, np.ndarray]], Mapping[str, np.ndarray]] | None = None,
                     backend_name: str = "mcmc", moves: str = "de", tau_rtol: float = 0.01,
                     log_every_s: float | None = None, provenance: dict | None = None, restart: bool = False,
                     checkpoint_overhead: float = 0.05) -> Posterior:
    """Sample the posterior with emcee until the chain is longer than ``target_tau`` tau.

    Parameters
    ----------
    logpost : callable
        Log posterior of the free vector (internal coordinates); picklable if ``pool`` is used.
    params : ParameterSet
    start : ndarray
        Centre of the initial ball (the MAP), internal coordinates. Ignored when resuming.
    nwalkers : int, optional
        ``>= 2 ndim``; default ``max(32, 4 ndim)``.
    backend_path : path, optional
        HDF5 chain file (:class:`pipeline.infer.chain.Chain`, emcee's HDF5 layout, checkpointed
        atomically and locked for the run); an existing chain there is continued.
    max_steps : int
        Cap on the total chain length (including steps of earlier runs on the same backend).
    check_every : int
        Steps between autocorrelation checks.
    target_tau : float
        Required chain length in units of the largest tau.
    progress : bool
        tqdm progress bar (emcee's ``progress``).
    log_every_s : float, optional
        Also log a progress line (step, tau estimate, acceptance) this often, in seconds
        (:class:`pipeline.infer.progress.ProgressLog`).
    pool : None, int or object with ``map``
        An int > 1 starts that many worker processes for the walkers; ``None`` or 1 runs serially.
    seed : int
        Seed of the initial ball and of a fresh chain's random state.
    start_sd : ndarray, optional
        Posterior standard deviations (e.g. the fit's Laplace sd) to size the initial ball.
    derived : callable, optional
        Maps a dict of physical sample arrays (fixed parameters included) to derived quantities.
    tau_rtol : float
        Largest relative change of every tau between checks that counts as settled (1 %, the emcee
        tutorial's rule; the noise of the tau estimator alone keeps it above 1 % for roughly
        150-200 tau on this problem, so calibration studies use a looser value and say so).
    moves : {'de', 'stretch'}
        ``'de'``: 80 % differential-evolution and 20 % DE-snooker moves, whose autocorrelation times
        on the correlated, nearly Gaussian posteriors of this problem are about a third of the
        stretch move's (bench_infer reports tau); ``'stretch'``: emcee's default move.

    provenance : dict, optional
        :func:`pipeline.infer.chain.provenance` of this run; an existing chain must match it.
    restart : bool
        Start a new chain even if ``backend_path`` holds one (replaced at the first checkpoint).
    checkpoint_overhead : float
        Largest fraction of the time spent writing checkpoints of the chain.

    Returns
    -------
    Posterior
    """
    ndim = params.ndim
    nwalkers = default_walkers(nwalkers, ndim)
    if nwalkers < 2 * ndim:
        raise InputError(f"fit.sampler.nwalkers = {nwalkers} must be at least 2 x {ndim} free parameters.")
    if max_steps < 1 or check_every < 1:
        raise InputError("fit.sampler: max_steps and check_every must be >= 1.")
    rng = np.random.default_rng(seed)
    backend = None
    hold = contextlib.ExitStack()
    if isinstance(backend_path, chain_mod.Chain):  # opened (and checked) by the caller
        backend, backend_path = backend_path, backend_path.path
        hold.enter_context(chain_mod.locked(backend_path))
    elif backend_path is not None:
        check_writable(backend_path)
        hold.enter_context(chain_mod.locked(backend_path))
        try:
            backend = chain_mod.Chain.open(backend_path, nwalkers, ndim, name=backend_name, provenance=provenance,
                                           restart=restart, overhead=checkpoint_overhead)
        except BaseException:
            hold.close()
            raise
    own_pool = None
    fn = logpost
    if isinstance(pool, int):
        if pool > 1:
            # the workers inherit the log posterior at fork; each task then ships only theta
            # (pickling the likelihood and its forward model for every batch of walkers cost
            # about as much as evaluating them)
            own_pool = multiprocessing.get_context("fork").Pool(pool, initializer=_set_worker_logpost,
                                                                 initargs=(logpost,))
            fn = _worker_logpost
        pool = _EvenPool(own_pool, pool) if own_pool is not None else None
    t0 = time.perf_counter()
    try:
        sampler = emcee.EnsembleSampler(nwalkers, ndim, fn, backend=backend, pool=pool, moves=_moves(moves))
        done = sampler.iteration
        resumed = done > 0
        if resumed:
            state = sampler.get_last_sample()  # coordinates, log probabilities and random state
        else:
            state = _ball(logpost, params, np.asarray(start, float), nwalkers, start_sd, rng)
            sampler.random_state = np.random.RandomState(seed).get_state()
        old_tau = None
        if resumed and done >= 2 * check_every:
            old_tau = integrated_time(sampler.get_chain()[: done - done % check_every - check_every])
        converged = False
        tau = np.full(ndim, np.inf)

        def check() -> bool:
            # tau of the chain after a burn-in of twice the previous estimate: the collapse of the
            # small initial ball would otherwise inflate tau and keep it drifting for a long time
            nonlocal old_tau, tau
            it = sampler.iteration
            burn = int(min(2 * np.max(old_tau), it // 2)) if old_tau is not None and np.all(np.isfinite(old_tau)) else 0
            tau = integrated_time(sampler.get_chain(discard=burn))
            ok = (np.all(np.isfinite(tau)) and it - burn > target_tau * np.max(tau)
                  and old_tau is not None and np.all(np.abs(old_tau - tau) < tau_rtol * tau))
            old_tau = tau
            return bool(ok)

        if resumed and done % check_every == 0 and done >= check_every:
            converged = check()
        remaining = max_steps - sampler.iteration
        if not converged and remaining > 0:
            log = ProgressLog(max_steps, log_every_s) if log_every_s else None
            for _ in sampler.sample(state, iterations=remaining, progress=progress):
                if log is not None:
                    log.update(sampler)
                if sampler.iteration % check_every == 0 and check():
                    converged = True
                    break
    except BaseException:
        if own_pool is not None:  # Ctrl-C or an error: do not wait for the walkers in flight
            own_pool.terminate()
            own_pool = None
        raise
    finally:
        if own_pool is not None:
            own_pool.close()
            own_pool.join()
        try:
            if backend is not None:
                backend.checkpoint()  # whatever the run did is kept, also after Ctrl-C
        finally:
            hold.close()
    elapsed = time.perf_counter() - t0
    return _summarise(sampler, params, converged, max_steps, target_tau, elapsed, derived, resumed, backend_path,
                      tau_rtol)


def _summarise(sampler: emcee.EnsembleSampler, params: ParameterSet, converged: bool, max_steps: int,
               target_tau: float, elapsed: float, derived, resumed: bool, backend_path,
               tau_rtol: float = 0.01) -> Posterior:
    chain = sampler.get_chain()
    n_steps, nwalkers, ndim = chain.shape
    tau0 = integrated_time(chain)
    finite = bool(np.all(np.isfinite(tau0)))
    burn = int(min(2 * np.max(tau0), n_steps // 2)) if finite else n_steps // 2
    tau = integrated_time(chain[burn:]) if finite else tau0  # as in the stopping rule: after burn-in
    tau_max = float(np.max(tau))
    finite = math.isfinite(tau_max) and tau_max > 0  # a chain of a few steps can give tau = 0
    thin = max(1, int(0.5 * np.min(tau))) if finite else 1
    flat = chain[burn::thin].reshape(-1, ndim)
    phys = params.physical(flat)
    n_after = n_steps - burn
    # no effective sample size where tau could not be estimated (0 on a chain of a few steps)
    ess = np.where(tau > 0, n_after * nwalkers / np.where(tau > 0, tau, 1.0), np.nan)
    cap_hit = (not converged) and n_steps >= max_steps
    if converged:
        reason = (f"chain of {n_steps} steps ({n_steps - burn} after burn-in) is {(n_steps - burn) / tau_max:.0f} x tau_max = {tau_max:.1f} long "
                  f"(target {target_tau:g}) and tau changed by < {100 * tau_rtol:g} %")
    elif cap_hit and finite and (n_steps - burn) > target_tau * tau_max:
        reason = (f"stopped at the cap max_steps = {max_steps}: the chain is {(n_steps - burn) / tau_max:.1f} x "
                  f"tau_max = {tau_max:.1f} long (target {target_tau:g}) but tau still changed by more than "
                  f"{100 * tau_rtol:g} % between the last two checks")
    elif cap_hit:
        reason = (f"stopped at the cap max_steps = {max_steps} before reaching {target_tau:g} tau "
                  f"(chain is {(n_steps - burn) / tau_max:.1f} x tau_max = {tau_max:.1f} after burn-in)" if finite else
                  f"stopped at the cap max_steps = {max_steps}; tau could not be estimated")
    else:
        reason = "sampling interrupted before convergence"
    per = {}
    for i, p in enumerate(params.free):
        d = _interval_summary(phys[:, i])
        d.update(tau=float(tau[i]), ess=float(ess[i]), unit=p.unit)
        per[p.name] = d
    values = sample_values(phys, params)
    der = {}
    if derived is not None:
        for k, v in dict(derived(values)).items():
            der[k] = _interval_summary(np.asarray(v, float))
    acc = np.asarray(sampler.acceptance_fraction, float)
    summary = {
        "parameters": per,
        "fixed": {p.name: p.fixed for p in params.parameters if p.fixed is not None},
        "derived": der,
        "acceptance_fraction": float(np.mean(acc)),
        "acceptance_fraction_min": float(np.min(acc)),
        "tau": {p.name: float(t) for p, t in zip(params.free, tau)},
        "tau_max": tau_max,
        "n_eff_min": float(np.min(ess)),
        "n_steps": n_steps,
        "nwalkers": nwalkers,
        "burn_in": burn,
        "thin": thin,
        "n_samples": int(len(phys)),
        "converged": bool(converged),
        "cap_hit": bool(cap_hit),
        "reason": reason,
        "target_tau": target_tau,
        "max_steps": max_steps,
        "time_s": elapsed,
        "resumed": resumed,
        "backend": None if backend_path is None else str(backend_path),
    }
    return Posterior(summary=_json_safe(summary), samples=phys, names=params.names)


# ----------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``rrte sample``."""
    parser.add_argument("centerlines", nargs="+", metavar="CENTERLINE.csv", help="centerline CSV(s) of one experiment")
    parser.add_argument("-c", "--config", required=True, help="YAML config with a fit section")
    parser.add_argument("-o", "--output", required=True, help="emcee HDF5 backend (continued if it exists)")
    parser.add_argument("--fit", default=None, help="fit JSON from rrte fit to start from (else a MAP fit is run first)")
    parser.add_argument("--summary", default=None, help="summary JSON (default: OUTPUT with .json)")
    parser.add_argument("--max-steps", type=int, default=None, help="override fit.sampler.max_steps")
    parser.add_argument("--nwalkers", type=int, default=None, help="override fit.sampler.nwalkers")
    parser.add_argument("--workers", type=int, default=None, help="processes for the walkers (default: all cores)")
    parser.add_argument("--seed", type=int, default=None, help="override fit.sampler.seed")
    parser.add_argument("--no-progress", action="store_true",
                        help="no progress bar: a progress line (step, tau estimate, acceptance) every 10 s instead")
    parser.add_argument("--restart", action="store_true",
                        help="start a new chain even if OUTPUT holds one (e.g. of another config or centerlines)")
    parser.add_argument("--move-to", default=None, metavar="FINAL",
                        help="when sampling ends, rename the chain to FINAL (the summary names FINAL); the "
                             "workflow samples into a scratch folder that survives an interrupted job")


def _available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def command(args: argparse.Namespace) -> int:
    """``rrte sample``: emcee posterior; 0 if converged, 1 if the cap was hit (summary says so)."""
    out = Path(args.output)
    summary_path = Path(args.summary) if args.summary else out.with_suffix(".json")
    check_writable(out)
    check_writable(summary_path)
    if args.move_to:
        check_writable(args.move_to)
    with chain_mod.locked(out):  # the whole run: a second sampler on this chain is refused at once
        return _sample_command(args, out, summary_path)


def _sample_command(args: argparse.Namespace, out: Path, summary_path: Path) -> int:
    from . import image_offset
    from .fit import build_problem, optimizer_kwargs
    from .identified import identified_summary, photo_times, sampler_parameters
    from .likelihood import LogPosterior

    cfg, fs, params, like = build_problem(args.centerlines, args.config)
    sm = fs["sampler"]
    fit = _read_fit(args.fit, params.names) if args.fit else None
    nwalkers = default_walkers(args.nwalkers or sm["nwalkers"], params.ndim)
    # the sampler's coordinates: along D t + sigma0^2/2 when D and sigma0 are both free; the chain
    # records them, so that a chain sampled in other coordinates is never continued
    times = photo_times(cfg)
    coords = sampler_parameters(params, times)
    prov = chain_mod.provenance(cfg, args.centerlines, args.fit, nwalkers, params.names,
                                None if coords is params else coords.coordinates)
    # refuse a chain of another experiment before spending time on a fit
    chain = chain_mod.Chain.open(out, nwalkers, params.ndim, provenance=prov, restart=args.restart)
    if fit is not None:
        fitted = fit.get("extra", {}).get("likelihood") or {}
        if fitted.get("corr_length_px") is not None and like.corr_length_px is None:
            like.corr_length_px = fitted["corr_length_px"]
        if fitted.get("sigma_scale") is not None and like.sigma_scale is None:
            like.sigma_scale = fitted["sigma_scale"]
        if fitted.get("long_sd_px") is not None and like.long_sd_px is None:
            like.long_sd_px = fitted["long_sd_px"]
        start = params.from_dict(fit["estimates"])
        sd, cov = fit.get("laplace_sd"), fit.get("laplace_cov")
        _apply_image_offsets(fit, fs, cfg, like, args)
    else:
        res = image_offset.map_fit(cfg, fs, params, like, args.centerlines, optimizer_kwargs(fs))
        if not res.converged:
            raise InputError(f"{args.config}: the MAP fit did not converge ({res.reason}); cannot start the sampler.")
        start, sd, cov = np.asarray(res.theta), res.laplace_sd, res.laplace_cov
    if like.noise_to_estimate(params.names):
        like.estimate_noise(params.to_dict(start))
    start_sd = None if not sd else np.array([sd[n] for n in params.names])
    if coords is not params:
        start_sd = None if cov is None else np.sqrt(np.diag(coords.cov_from_base(start, cov)))
        start = coords.from_base(start)
    workers = args.workers or sm.get("workers") or _available_cores()
    post = sample_posterior(LogPosterior(coords, like), coords, start,
                            nwalkers=nwalkers, backend_path=chain, provenance=prov, restart=args.restart,
                            max_steps=args.max_steps or sm["max_steps"], check_every=sm["check_every"],
                            target_tau=sm["target_tau"], tau_rtol=sm["tau_rtol"], progress=not args.no_progress,
                            log_every_s=10.0 if args.no_progress else None,
                            pool=workers if workers > 1 else None,
                            seed=args.seed if args.seed is not None else sm["seed"], start_sd=start_sd,
                            derived=_config_derived(cfg))
    post.summary["identified"] = _json_safe(identified_summary(sample_values(post.samples, params), times))
    if coords is not params:
        post.summary["sampler_coordinates"] = _json_safe(coords.describe())
    post.summary["likelihood"] = _json_safe(like.settings())
    post.summary["inputs"] = [str(p) for p in args.centerlines]
    post.summary["index_table"] = index_table.from_medium(cfg["medium"]).record()
    if args.move_to:
        # rename before the summary is written, so that the summary never names a missing file
        os.replace(out, args.move_to)
        out = args.move_to
        post.summary["backend"] = str(out)
    post.write_json(summary_path)
    state = "converged" if post.summary["converged"] else "NOT converged"
    print(f"rrte sample: {state} ({post.summary['reason']}) -> {out}, {summary_path}")
    return 0 if post.summary["converged"] else 1


def _apply_image_offsets(fit: dict, fs: dict, cfg: dict, like, args: argparse.Namespace) -> None:
    """The fit's image-offset correction (fit.json ``extra.image_offsets``) applied to the data, so
    that the chain samples the likelihood the fit maximised (:mod:`pipeline.infer.image_offset`)."""
    from . import image_offset

    rec = (fit.get("extra") or {}).get("image_offsets")
    if rec:
        image_offset.apply_record(rec, like.datasets, args.centerlines, cfg, fs["likelihood"]["coordinates"],
                                  source=str(args.fit))
    elif image_offset.enabled(fs):
        print(f"rrte sample: {args.fit} has no image offsets (a fit without fit.image_offsets); "
              "the data are sampled uncorrected", file=sys.stderr)


def _read_fit(path: str, names: list[str]) -> dict:
    """The fit JSON of ``rrte fit`` that the chain starts from (InputError if it is not one)."""
    try:
        fit = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: fit file not found.") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a folder; --fit must name the fit JSON written by rrte fit.") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read the fit file ({exc.__class__.__name__}).") from None
    except ValueError:
        raise InputError(f"{path}: not a valid fit JSON file.") from None
    if not isinstance(fit, dict):
        raise InputError(f"{path}: not a fit JSON file (expected an object with 'estimates').")
    if not fit.get("converged") or fit.get("estimates") is None:
        raise InputError(f"{path}: the fit did not converge ({fit.get('reason')}); refit before sampling.")
    if fit.get("free") != names:
        raise InputError(f"{path}: fitted parameters {fit.get('free')} differ from the config's {names}.")
    return fit


def _config_derived(cfg: dict) -> Callable | None:
    """Derived quantities the physical forward model offers (``pipeline.infer.forward.derived``), if any."""
    import importlib

    try:
        forward = importlib.import_module("pipeline.infer.forward")
    except ModuleNotFoundError as exc:
        if exc.name == "pipeline.infer.forward":
            return None
        raise
    fn = getattr(forward, "derived_quantities", None)
    return (lambda v: fn(v, cfg)) if fn is not None else None


# ----------------------------------------------------------------------------- calibration and bench
def toy_problem(fixed: Mapping[str, float] | None = None, corr_parameter: bool = True):
    """The toy model and its parameter set (``corr_length_px`` as a fitted parameter if asked)."""
    from .priors import Parameter
    from .toy_curves import ToyBounce

    model = ToyBounce()
    base = model.default_parameters(fixed)
    plist = list(base.parameters)
    if corr_parameter:
        # correlation length of the extraction noise along the beam, 3-40 px (a few point spacings)
        c = Parameter("corr_length_px", "px", 3.0, 40.0, "loguniform", scale="log")
        if fixed and "corr_length_px" in fixed:
            c.fixed = float(fixed["corr_length_px"])
        plist.append(c)
    return model, ParameterSet(plist)


def calibration_run(n_datasets: int = 100, *, seed: int = 0, correlation: str = "ar1",
                    fixed: Mapping[str, float] | None = None, spacing_px: float = 6.0, max_steps: int = 6000,
                    target_tau: float = 50.0, tau_rtol: float = 0.05, nwalkers: int | None = None,
                    map_maxeval: int = 5000, progress: bool = False) -> dict[str, Any]:
    """Simulation-based calibration on the toy model: coverage of the 68 % and 95 % intervals.

    Each dataset draws its truth from the prior (the correlation length too, even when the
    likelihood does not fit it), simulates an AR(1)-correlated centerline, fits the MAP and samples
    the posterior; a parameter is covered when its truth lies inside the central interval.
    ``correlation='ar1'`` fits ``corr_length_px``; ``'thin'`` and ``'none'`` use the two-stage
    plug-in of :func:`pipeline.infer.fit.fit_with_correlation`. ``map_maxeval`` is the MAP fit's
    evaluation budget (global stage and each of its 4 local polishes); the MAP only starts the
    chains, so a problem with few free parameters needs less than the default.
    """
    from .fit import fit_map, fit_with_correlation
    from .likelihood import CenterlineData, Likelihood, LogPosterior
    from .toy_curves import simulate_observation

    _, truth_params = toy_problem(fixed, corr_parameter=True)
    model, params = toy_problem(fixed, corr_parameter=(correlation == "ar1"))
    rng = np.random.default_rng(seed)
    names = params.names + ["D"]
    hits = {lvl: {n: [] for n in names} for lvl in ("68", "95")}
    n_fit_bad = n_post_bad = 0
    records: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    for k in range(n_datasets):
        truth = truth_params.to_dict(truth_params.sample_prior(1, rng)[0])
        obs = simulate_observation(model, truth, rng, spacing_px=spacing_px, corr_length_px=truth["corr_length_px"])
        data = CenterlineData(obs.points, obs.sigma, obs.s, name=f"sbc{k}")
        like = Likelihood([data], model, correlation=correlation)
        kw = dict(n_starts=4, maxeval=map_maxeval, seed=seed + k)
        fit = fit_map(LogPosterior(params, like), params, **kw) if correlation == "ar1" else \
            fit_with_correlation(like, params, **kw)
        n_fit_bad += not fit.converged
        sd = np.array([fit.laplace_sd[n] for n in params.names]) if fit.laplace_sd else None
        post = sample_posterior(LogPosterior(params, like), params, np.asarray(fit.theta), nwalkers=nwalkers,
                                max_steps=max_steps, target_tau=target_tau, tau_rtol=tau_rtol, progress=False,
                                seed=seed + k, start_sd=sd, derived=model.derived)
        n_post_bad += not post.summary["converged"]
        summ = dict(post.summary["parameters"])
        summ["D"] = post.summary["derived"]["D"]
        tv = dict(truth)
        tv["D"] = float(model.derived({"ell": np.array(truth["ell"])})["D"])
        for n in names:
            for lvl in ("68", "95"):
                lo, hi = summ[n]["ci" + lvl]
                hits[lvl][n].append(lo <= tv[n] <= hi)
        lpost = LogPosterior(params, like)
        records.append({"D_true": tv["D"], "D_median": summ["D"]["median"], "D_ci68": summ["D"]["ci68"],
                        "D_ci95": summ["D"]["ci95"], "fit_converged": fit.converged,
                        "posterior_converged": post.summary["converged"], "tau_max": post.summary["tau_max"],
                        # > 0: the fit found a higher posterior than the truth's (as a MAP should)
                        "logpost_map_minus_truth": fit.log_posterior - lpost(params.from_dict(truth))})
        if progress:
            c68 = np.mean(hits["68"]["D"])
            c95 = np.mean(hits["95"]["D"])
            print(f"sbc[{correlation}] {k + 1}/{n_datasets}: D coverage 68 % {c68:.3f}, 95 % {c95:.3f} "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)
    per = {lvl: {n: float(np.mean(v)) for n, v in hits[lvl].items()} for lvl in hits}
    pooled = {lvl: float(np.mean([x for n in params.names for x in hits[lvl][n]])) for lvl in hits}
    return {"correlation": correlation, "n_datasets": n_datasets, "coverage_68": per["68"]["D"],
            "coverage_95": per["95"]["D"], "coverage_68_pooled": pooled["68"], "coverage_95_pooled": pooled["95"],
            "coverage_68_by_parameter": per["68"], "coverage_95_by_parameter": per["95"],
            "fits_not_converged": n_fit_bad, "posteriors_not_converged": n_post_bad,
            "tau_rtol": tau_rtol, "target_tau": target_tau, "max_steps": max_steps, "time_s": time.perf_counter() - t0,
            "datasets": records}


#: Truth of the bench dataset: the paper's bouncing scene (laser 3.30 cm, layer 3 cm, DESIGN.md) after
#: one day of diffusion with D = 4.6e-10 m^2/s (REFERENCES.md 2), i.e. ell = sqrt(2 D t).
BENCH_TRUTH = {"ell": math.sqrt(2 * 4.6e-10 * 86400.0), "h": 0.030, "z0": 0.033, "theta0": 0.0,
               "s_extra_px": 0.1, "corr_length_px": 18.0}


def bench_infer(model: str = "toy", *, n_sbc: int = 100, n_compare: int = 30, seed: int = 0,
                progress: bool = False) -> dict[str, Any]:
    """Measured figures of the inference stage (``rrte bench infer``), on the toy forward model for now.

    ``forward_eval_us``: one forward evaluation; ``logpost_eval_us``: one log-posterior evaluation
    (forward + likelihood + prior); ``map_fit_s`` and ``posterior_s`` (default settings: 50 tau,
    1 % tau change) on one synthetic photo of :data:`BENCH_TRUTH`; ``d_rel_error`` of the posterior
    median of D; ``coverage_68/95`` of D from :func:`calibration_run` over ``n_sbc`` prior draws
    (AR(1) likelihood), and the same for the thinning and independent-points likelihoods over
    ``n_compare`` draws each (``compare``).
    """
    if model != "toy":
        raise InputError(f"bench infer: model {model!r} is not available; only 'toy' (the physical forward model is not built yet).")
    from .fit import fit_map
    from .likelihood import CenterlineData, Likelihood, LogPosterior
    from .toy_curves import simulate_observation

    toy, params = toy_problem()
    truth = dict(BENCH_TRUTH)
    n = 2000
    toy(truth)
    t = time.perf_counter()
    for _ in range(n):
        toy(truth)
    forward_us = (time.perf_counter() - t) / n * 1e6
    obs = simulate_observation(toy, truth, np.random.default_rng(seed), corr_length_px=truth["corr_length_px"])
    like = Likelihood([CenterlineData(obs.points, obs.sigma, obs.s, name="bench")], toy, correlation="ar1")
    lp = LogPosterior(params, like)
    x = params.from_dict(truth)
    lp(x)
    t = time.perf_counter()
    for _ in range(n):
        lp(x)
    logpost_us = (time.perf_counter() - t) / n * 1e6
    fit = fit_map(lp, params, seed=seed)
    sd = np.array([fit.laplace_sd[k] for k in params.names]) if fit.laplace_sd else None
    post = sample_posterior(lp, params, np.asarray(fit.theta), progress=progress, seed=seed, start_sd=sd,
                            derived=toy.derived)
    s = post.summary
    d_true = BENCH_TRUTH["ell"] ** 2 / (2 * toy.times[0])
    dsum = s["derived"]["D"]
    out = {
        "forward_model": "toy",
        "forward_eval_us": forward_us,
        "logpost_eval_us": logpost_us,
        "n_points": len(obs.s),
        "map_fit_s": fit.time_s,
        "map_converged": fit.converged,
        "map_evaluations": fit.evaluations["total"],
        "posterior_s": s["time_s"],
        "posterior_converged": s["converged"],
        "posterior_steps": s["n_steps"],
        "tau_max": s["tau_max"],
        "n_eff_min": s["n_eff_min"],
        "acceptance_fraction": s["acceptance_fraction"],
        "d_true": d_true,
        "d_median": dsum["median"],
        "d_rel_error": abs(dsum["median"] - d_true) / d_true,
        "d_rel_sd": dsum["sd"] / d_true,
        "d_ci95_contains_truth": bool(dsum["ci95"][0] <= d_true <= dsum["ci95"][1]),
    }
    sbc = calibration_run(n_sbc, seed=seed + 1, correlation="ar1", progress=progress)
    out.update(coverage_68=sbc["coverage_68"], coverage_95=sbc["coverage_95"],
               coverage_68_pooled=sbc["coverage_68_pooled"], coverage_95_pooled=sbc["coverage_95_pooled"],
               sbc=sbc)
    if n_compare > 0:
        out["compare"] = {c: calibration_run(n_compare, seed=seed + 2, correlation=c, progress=progress)
                          for c in ("thin", "none")}
    return _json_safe(out)
