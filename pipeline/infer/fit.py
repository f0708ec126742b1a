"""Maximum a posteriori fit with NLopt, and the ``rrte fit`` command (issue 5).

Strategy (REFERENCES.md 5, [NLopt]): every free parameter is mapped onto [0, 1] (log-scaled ones
in ``ln x``), a derivative-free global stage (DIRECT-L by default; CRS2-LM or MLSL-LDS) explores
the unit cube, then a local polish (BOBYQA by default, or Subplex) runs from the global optimum and
from ``n_starts - 1`` further starting points drawn from the prior; the best polish wins. A fit is
*converged* only when the winning polish stopped on its own tolerance (not on ``maxeval``), with a
finite objective. A non-converged fit reports ``estimates: null`` and the reason; its last point
is kept under ``last_point`` for diagnosis only.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import jsonschema
import nlopt
import numpy as np

from .. import config
from ..atomic import atomic_path, check_writable
from ..errors import InputError, NotBuiltError
from ..measure.centerline.result import FLAG_INVALID as _CENTERLINE_INVALID, FLAG_PREDICTED
from ..physics import index_table
from .identified import IdentifiedParameterSet, identified_from_fit, mixing_length_sq, photo_times
from .likelihood import CenterlineData, Likelihood, LogPosterior
from .priors import ParameterSet

#: a local polish is restarted from its result at most this often, while it gains more than
#: _POLISH_GAIN in log posterior (a hundredth of the 0.5 that one standard deviation is worth)
_POLISH_ROUNDS = 6
_POLISH_GAIN = 5e-3
GLOBAL_ALGS = ("GN_DIRECT_L", "GN_CRS2_LM", "G_MLSL_LDS")
LOCAL_ALGS = ("LN_BOBYQA", "LN_SBPLX")
#: NLopt result codes that mean "stopped because the tolerance was met".
TOLERANCE_CODES = {nlopt.SUCCESS: "SUCCESS", nlopt.FTOL_REACHED: "FTOL_REACHED",
                   nlopt.XTOL_REACHED: "XTOL_REACHED", nlopt.STOPVAL_REACHED: "STOPVAL_REACHED"}
RESULT_NAMES = {**TOLERANCE_CODES, nlopt.MAXEVAL_REACHED: "MAXEVAL_REACHED", nlopt.MAXTIME_REACHED: "MAXTIME_REACHED",
                nlopt.FAILURE: "FAILURE", nlopt.INVALID_ARGS: "INVALID_ARGS", nlopt.OUT_OF_MEMORY: "OUT_OF_MEMORY",
                nlopt.ROUNDOFF_LIMITED: "ROUNDOFF_LIMITED", nlopt.FORCED_STOP: "FORCED_STOP"}

#: Centerline CSV columns the extraction stage writes (DESIGN.md, "Contracts between stages").
CSV_COLUMNS = ("s_px", "x_px", "y_px", "x_undist_px", "y_undist_px", "sx_px", "sy_px", "width_px", "intensity", "flags")
#: flag bits of a centerline CSV row that is not a measurement: the extraction's own (fit failed,
#: outlier, masked, overlap, unresolved streaks) and predicted across a gap; one definition,
#: pipeline.measure.centerline.result's, so a bit added there is skipped here too
FLAG_INVALID = _CENTERLINE_INVALID | FLAG_PREDICTED

#: JSON Schema of the config's ``fit`` section: the one in configs/schema.json (its single source).
FIT_SCHEMA: dict = config.schema()["properties"]["fit"]


# ----------------------------------------------------------------------------- result
@dataclass
class FitResult:
    """Outcome of :func:`fit_map` (all values physical, in the parameters' units)."""

    estimates: dict[str, float] | None
    last_point: dict[str, float]
    theta: list[float]
    free: list[str]
    bounds: dict[str, list[float]]
    units: dict[str, str]
    objective: float
    log_posterior: float
    algorithm: dict[str, str]
    evaluations: dict[str, int]
    time_s: float
    status: dict[str, Any]
    converged: bool
    reason: str
    agreement: int
    at_bound: list[str]
    starts: list[dict[str, Any]] = field(default_factory=list)
    laplace_cov: list[list[float]] | None = None
    laplace_sd: dict[str, float] | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    #: D t + sigma0^2/2 of the earliest photo with its Laplace intervals (pipeline.infer.identified)
    identified: dict[str, Any] | None = None
    #: the n(w) table the forward model used (pipeline.physics.index_table.IndexTable.record)
    index_table: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (non-finite numbers become null)."""
        return _json_safe(asdict(self))

    def write_json(self, path: str | Path) -> None:
        """Write atomically to ``path``."""
        write_json(path, self.to_dict())


def _fmt_list(values: Sequence[float]) -> str:
    return "[" + ", ".join(f"{v:.3g}" for v in values) + "]"


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist())
    return obj


def write_json(path: str | Path, data: Mapping[str, Any]) -> None:
    """Atomically write ``data`` as indented JSON."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(_json_safe(dict(data)), indent=2) + "\n")


# ----------------------------------------------------------------------------- optimiser
class _Objective:
    """``-log posterior`` on the unit cube, counting evaluations; non-finite values are replaced by a
    finite penalty above the worst finite value seen, because NLopt's model-based local methods
    cannot digest infinities."""

    def __init__(self, logpost: Callable[[np.ndarray], float], params: ParameterSet):
        self.logpost = logpost
        self.params = params
        self.n = 0
        self.worst = -math.inf
        self.best = math.inf
        self.best_u: np.ndarray | None = None

    def __call__(self, u: np.ndarray, grad: np.ndarray) -> float:
        self.n += 1
        u = np.clip(u, 0.0, 1.0)
        val = -float(self.logpost(self.params.from_unit(u)))
        if not math.isfinite(val):
            return (self.worst + 1e3) if math.isfinite(self.worst) else 1e30
        if val > self.worst:
            self.worst = val
        if val < self.best:
            self.best, self.best_u = val, np.array(u)
        return val


def _run(opt: nlopt.opt, obj: _Objective, u0: np.ndarray) -> tuple[np.ndarray, float, int, int]:
    """Run one NLopt optimisation; return (u, f, status code, evaluations)."""
    opt.set_min_objective(obj)
    n0 = obj.n
    try:
        u = opt.optimize(np.clip(u0, 0.0, 1.0))
        f = opt.last_optimum_value()
        code = opt.last_optimize_result()
    except nlopt.RoundoffLimited:
        u, f, code = np.array(u0), math.inf, nlopt.ROUNDOFF_LIMITED
    except (RuntimeError, ValueError) as exc:
        u, f, code = np.array(u0), math.inf, nlopt.FAILURE
        obj.error = str(exc)
    return np.asarray(u, float), float(f), int(code), obj.n - n0


def _hessian(obj: "_Objective", u: np.ndarray, delta: np.ndarray) -> np.ndarray | None:
    """Central-difference Hessian of the objective on the unit cube (2 n^2 evaluations).

    The stencil is centred at ``u`` moved inside the cube by at most ``delta``, so that every point
    is a genuine evaluation (an estimate on a bound still gets its curvature).
    """
    n = len(u)
    c = np.clip(u, delta, 1 - delta)
    f0 = obj(c, None)
    H = np.empty((n, n))
    fp = np.empty(n)
    fm = np.empty(n)
    for i in range(n):
        e = np.zeros(n)
        e[i] = delta[i]
        fp[i], fm[i] = obj(c + e, None), obj(c - e, None)
        H[i, i] = (fp[i] - 2 * f0 + fm[i]) / delta[i] ** 2
    for i in range(n):
        for j in range(i + 1, n):
            ei = np.zeros(n)
            ej = np.zeros(n)
            ei[i], ej[j] = delta[i], delta[j]
            v = (obj(c + ei + ej, None) - obj(c + ei - ej, None) - obj(c - ei + ej, None)
                 + obj(c - ei - ej, None)) / (4 * delta[i] * delta[j])
            H[i, j] = H[j, i] = v
    return H if np.all(np.isfinite(H)) else None


def _whitening(H: np.ndarray) -> np.ndarray:
    """Matrix ``A`` with ``A^T H A ~ I``; flat or negative directions get a scale of at most 0.5."""
    w, V = np.linalg.eigh(0.5 * (H + H.T))
    scale = 1.0 / np.sqrt(np.maximum(np.abs(w), 1e-300))
    return V * np.minimum(scale, 0.5)


def _local(obj: "_Objective", alg: str, fun_u, z0: np.ndarray, lo: np.ndarray, hi: np.ndarray, step: np.ndarray,
           xtol: np.ndarray, ftol_abs: float, maxeval: int) -> tuple[np.ndarray, float, int, int]:
    n = len(z0)
    loc = nlopt.opt(getattr(nlopt, alg), n)
    loc.set_lower_bounds(lo)
    loc.set_upper_bounds(hi)
    loc.set_xtol_abs(xtol)
    loc.set_ftol_abs(ftol_abs)
    loc.set_maxeval(int(maxeval))
    loc.set_initial_step(step)
    best = [math.inf, None]

    def f(z, grad):
        v = fun_u(z)
        if v < best[0]:
            best[0], best[1] = v, np.array(z)
        return v

    loc.set_min_objective(f)
    n0 = obj.n
    try:
        z = loc.optimize(np.clip(z0, lo, hi))
        code = loc.last_optimize_result()
    except nlopt.RoundoffLimited:
        z, code = np.array(z0), nlopt.ROUNDOFF_LIMITED
    except (RuntimeError, ValueError):
        z, code = np.array(z0), nlopt.FAILURE
    fz = best[0]
    if best[1] is not None:
        z = best[1]
    return np.asarray(z, float), float(fz), int(code), obj.n - n0


def _polish(obj: "_Objective", u0: np.ndarray, alg: str, maxeval: int, step0: float, xtol: float,
            ftol_abs: float) -> tuple[np.ndarray, float, int, int, np.ndarray | None]:
    """Local polish of one start: a box-constrained run, then whitened runs until they stop gaining.

    Derivative-free local methods crawl along the long, thin valleys that strongly correlated
    parameters make (laser height and angle against the profile parameters). After the first run
    the Hessian is estimated by finite differences and the search continues in whitened
    coordinates ``u = u* + A w`` (``A^T H A = I``), where the valley is round and the tolerance
    ``1e-3`` in ``w`` means a thousandth of a posterior standard deviation. Rounds repeat (new
    Hessian at the new point) while they gain more than ``_POLISH_GAIN``.

    Returns ``(u, objective, status code, evaluations, Hessian or None)``.
    """
    n = len(u0)
    n_start = obj.n
    fun_box = lambda z: obj(z, None)  # noqa: E731
    step = np.minimum(step0, np.maximum(np.minimum(u0, 1 - u0), 1e-4))
    # the box run only has to bring the start near an optimum; the whitened rounds finish the job
    u, f, code, _ = _local(obj, alg, fun_box, u0, np.zeros(n), np.ones(n), step, np.full(n, xtol), ftol_abs,
                           max(maxeval // 4, 1))
    H = None
    A = None
    delta = np.full(n, 1e-3)
    for _round in range(_POLISH_ROUNDS):
        left = maxeval - (obj.n - n_start)
        if left < 2 * n * n + 4 * n + 4:
            return u, f, nlopt.MAXEVAL_REACHED, obj.n - n_start, H
        H = _hessian(obj, u, delta) if A is None else _hessian_along(obj, u, A)
        if H is None:
            break
        A = _whitening(H)
        fun_w = lambda w, u=u, A=A: obj(u + A @ w, None)  # noqa: E731
        left = maxeval - (obj.n - n_start)
        w, fw, code, _ = _local(obj, alg, fun_w, np.zeros(n), np.full(n, -50.0), np.full(n, 50.0),
                                np.full(n, 0.5), np.full(n, 1e-3), ftol_abs, left)
        gain = f - fw
        if fw < f:
            u, f = np.clip(u + A @ w, 0.0, 1.0), fw
        if code not in TOLERANCE_CODES:
            break
        if gain < _POLISH_GAIN:
            break
    if A is not None and maxeval - (obj.n - n_start) > 2 * n * n + 1:
        # the reported curvature: at the final point, along the last principal axes
        H2 = _hessian_along(obj, u, A)
        H = H2 if H2 is not None else H
    return u, f, code, obj.n - n_start, H


def _hessian_along(obj: "_Objective", u: np.ndarray, A: np.ndarray) -> np.ndarray | None:
    """Hessian on the unit cube from central differences along the columns of ``A`` (one step each).

    With ``A`` from a previous Hessian the columns are the principal axes scaled to one posterior
    standard deviation: every stencil point is then about one sd from ``u``. Axis-aligned steps
    of a marginal sd would be many *conditional* sd for strongly correlated parameters (far
    outside the quadratic region), and much smaller steps resolve the objective's small kinks (a
    point switching to the neighbouring segment of the predicted polyline, most at the sharp
    corners of reflections), which add (slope jump) / step to the curvature.
    """
    n = len(u)
    f0 = obj(u, None)
    Hw = np.empty((n, n))
    fp = np.empty(n)
    fm = np.empty(n)
    for i in range(n):
        fp[i], fm[i] = obj(u + A[:, i], None), obj(u - A[:, i], None)
        Hw[i, i] = fp[i] - 2 * f0 + fm[i]
    for i in range(n):
        for j in range(i + 1, n):
            v = (obj(u + A[:, i] + A[:, j], None) - obj(u + A[:, i] - A[:, j], None)
                 - obj(u - A[:, i] + A[:, j], None) + obj(u - A[:, i] - A[:, j], None)) / 4
            Hw[i, j] = Hw[j, i] = v
    if not np.all(np.isfinite(Hw)):
        return None
    Ai = np.linalg.inv(A)
    return Ai.T @ Hw @ Ai


def fit_map(logpost: Callable[[np.ndarray], float], params: ParameterSet, *, global_alg: str = "GN_DIRECT_L",
            local_alg: str = "LN_BOBYQA", n_starts: int = 4, maxeval: int = 3000, seed: int = 0,
            x0: np.ndarray | None = None, global_maxeval: int | None = None, xtol: float = 1e-7,
            ftol_abs: float = 1e-9) -> FitResult:
    """Maximum a posteriori estimate: global stage on the unit cube, then multi-start local polish.

    Parameters
    ----------
    logpost : callable
        Log posterior of the free vector in internal coordinates (``-inf`` where impossible).
    params : ParameterSet
        Bounds and names.
    global_alg : {'GN_DIRECT_L', 'GN_CRS2_LM', 'G_MLSL_LDS'}
    local_alg : {'LN_BOBYQA', 'LN_SBPLX'}
    n_starts : int
        Number of local polishes: from the global optimum, from ``x0`` if given, the rest from prior draws.
    maxeval : int
        Evaluation budget of each local polish (and of the global stage unless ``global_maxeval``).
    global_maxeval : int, optional
        Budget of the global stage; 0 skips it (then ``x0`` is required and the polishes start
        from ``x0`` and from prior draws).
    seed : int
        Seeds NLopt's stochastic algorithms and the prior draws.
    x0 : ndarray, optional
        An extra starting point (internal coordinates), e.g. a previous fit.
    xtol, ftol_abs : float
        Local stopping tolerances: step in the unit cube, change of ``-log posterior``.

    Returns
    -------
    FitResult
    """
    if global_alg not in GLOBAL_ALGS:
        raise InputError(f"fit.optimizer.global = {global_alg!r} must be one of {', '.join(GLOBAL_ALGS)}.")
    if local_alg not in LOCAL_ALGS:
        raise InputError(f"fit.optimizer.local = {local_alg!r} must be one of {', '.join(LOCAL_ALGS)}.")
    if n_starts < 1 or maxeval < 1:
        raise InputError("fit.optimizer: n_starts and maxeval must be >= 1.")
    n = params.ndim
    t0 = time.perf_counter()
    nlopt.srand(int(seed))
    rng = np.random.default_rng(seed)
    obj = _Objective(logpost, params)

    skip_global = global_maxeval == 0
    if skip_global and x0 is None:
        raise InputError("fit_map: skipping the global stage (global_maxeval = 0) needs a starting point x0.")
    origins: list[tuple[str, np.ndarray]] = []
    code_g, ng = nlopt.SUCCESS, 0
    if not skip_global:  # --- global stage
        g = nlopt.opt(getattr(nlopt, global_alg), n)
        g.set_lower_bounds(np.zeros(n))
        g.set_upper_bounds(np.ones(n))
        g.set_maxeval(int(global_maxeval or maxeval))
        if global_alg == "G_MLSL_LDS":
            # loose local tolerances inside MLSL, one tight polish afterwards (REFERENCES.md 5 [NLopt])
            inner = nlopt.opt(getattr(nlopt, local_alg), n)
            inner.set_ftol_rel(1e-4)
            inner.set_xtol_rel(1e-3)
            g.set_local_optimizer(inner)
        u_mid = params.to_unit(params.sample_prior(1, rng)[0]) if global_alg != "GN_DIRECT_L" else np.full(n, 0.5)
        ug, fg, code_g, ng = _run(g, obj, u_mid)
        if obj.best_u is not None and obj.best <= fg:
            ug, fg = obj.best_u.copy(), obj.best
        origins.append(("global", ug))

    # --- local polishes: small first steps from the global optimum and x0, larger from prior draws
    if x0 is not None:
        origins.append(("x0", np.clip(params.to_unit(np.asarray(x0, float)), 0, 1)))
    if n_starts > len(origins):
        origins += [("prior", params.to_unit(d)) for d in params.sample_prior(n_starts - len(origins), rng)]
    starts = []
    for k, (origin, u0) in enumerate(origins):
        big = 0.05 if origin == "prior" else 0.01
        u, f, code, ne, hess = _polish(obj, u0, local_alg, maxeval, big, xtol, ftol_abs)
        starts.append({"start": k, "origin": origin,
                       "objective": f, "status": RESULT_NAMES.get(code, str(code)), "code": code,
                       "evaluations": ne, "estimate": params.to_dict(params.from_unit(u)), "_u": u, "_H": hess})
    best = min(starts, key=lambda s: s["objective"] if math.isfinite(s["objective"]) else math.inf)
    u_best = best.pop("_u")
    H_best = best.pop("_H")
    for s in starts:
        s.pop("_u", None)
        s.pop("_H", None)
    cov = None
    if H_best is not None:
        # Laplace approximation: covariance of the internal coordinates from the unit-cube Hessian
        try:
            w, V = np.linalg.eigh(H_best)
            if np.all(w > 0):
                scale = params.upper - params.lower
                cov = (V / w) @ V.T * np.outer(scale, scale)
        except np.linalg.LinAlgError:
            cov = None
    theta = params.from_unit(u_best)
    f_best = float(best["objective"])
    # starts that reached the same optimum: within 0.05 in log posterior (far below one sigma, 0.5)
    agreement = sum(1 for s in starts if math.isfinite(s["objective"]) and s["objective"] - f_best < 0.05)
    at_bound = [p.name for p, u in zip(params.free, u_best) if min(u, 1 - u) < 1e-6]

    reasons = []
    converged = True
    if not math.isfinite(f_best):
        converged = False
        reasons.append("no start reached a finite log posterior")
    elif best["code"] not in TOLERANCE_CODES:
        converged = False
        reasons.append(f"the best local polish stopped with {best['status']} after {best['evaluations']} "
                       f"evaluations, before reaching its tolerance (maxeval = {maxeval})")
    if converged:
        reasons.append(f"local polish ({local_alg}) reached its tolerance ({best['status']})")
        if len(starts) > 1:
            reasons.append(f"{agreement} of {len(starts)} starts reached the best objective")
        if at_bound:
            reasons.append(f"estimate on a bound for {', '.join(at_bound)}")
    last = params.to_dict(theta)
    return FitResult(
        estimates=last if converged else None,
        last_point=last,
        theta=[float(t) for t in theta],
        free=params.names,
        bounds={p.name: [p.lower, p.upper] for p in params.parameters},
        units={p.name: p.unit for p in params.parameters},
        objective=f_best,
        log_posterior=-f_best,
        algorithm={"global": global_alg, "local": local_alg},
        evaluations={"global": ng, "local": int(sum(s["evaluations"] for s in starts)), "total": obj.n},
        time_s=time.perf_counter() - t0,
        status={"global": {"code": code_g, "name": RESULT_NAMES.get(code_g, str(code_g))},
                "local": {"code": best["code"], "name": best["status"]}},
        converged=converged,
        reason="; ".join(reasons),
        agreement=agreement,
        at_bound=at_bound,
        starts=starts,
        laplace_cov=None if cov is None else cov.tolist(),
        laplace_sd=None if cov is None else {nm: float(math.sqrt(c)) for nm, c in zip(params.names, np.diag(cov))},
    )


#: Rounds of noise estimation and fit, and the change (in log) of every setting at which they stop.
NOISE_ROUNDS = 10
NOISE_RTOL = 0.02
#: Rounds whose settings (used and re-estimated) are averaged when the rounds did not settle.
NOISE_AVERAGE = 4
#: Largest factor by which a creeping setting's step is extrapolated (Aitken's delta^2 rule).
_NOISE_MAX_EXTRAPOLATION = 5.0


def _noise_step(d: np.ndarray, d_prev: np.ndarray | None, damping: np.ndarray) -> np.ndarray:
    """The next change of the log noise settings, given the last two re-estimate-minus-used changes.

    The re-estimate ``g(x)`` of a setting ``x`` is a map whose fixed point is wanted. Where ``d``
    flips sign from the previous round the map overshoots (it oscillates: with the 'thin'
    likelihood ``g`` is even a step function, and it cycles between two or three values), so that
    setting's step is halved from then on (``damping``, updated in place); where it keeps its
    sign and shrinks by a ratio ``q < 1`` the iteration creeps towards the fixed point
    geometrically (curve and noise trade off), and the step is extrapolated to the limit of that
    geometric series, ``d / (1 - q)`` (Aitken), at most :data:`_NOISE_MAX_EXTRAPOLATION` ``d``.
    """
    if d_prev is None:
        return damping * d
    damping[d * d_prev < 0] *= 0.5
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.where(d * d_prev > 0, d / d_prev, 0.0)
    gain = np.where((q > 0) & (q < 1), np.minimum(1.0 / (1.0 - q), _NOISE_MAX_EXTRAPOLATION), 1.0)
    return damping * gain * d


def fit_with_correlation(likelihood: Likelihood, params: ParameterSet, **kw: Any) -> FitResult:
    """MAP fit that first estimates the noise settings (correlation length, error scale) it lacks.

    When the likelihood has no fixed ``corr_length_px`` (with ``correlation`` 'ar1' or 'thin'), no
    fixed ``sigma_scale`` or no fixed ``long_sd_px`` (the slow component, Gaussian noise), and the
    parameter set does not fit them, a first fit (without the slow component) treats the points
    as independent with the reported errors (still a consistent estimator of the curve), the
    missing settings are estimated from its residuals by maximum likelihood
    (:meth:`~pipeline.infer.likelihood.Likelihood.estimate_noise`), and a second fit, started from the
    first, uses them; estimation and fit alternate until no setting changes by more than
    :data:`NOISE_RTOL` in log. The rounds always end: a setting that oscillates is damped, one that
    creeps is extrapolated (:func:`_noise_step`), and after :data:`NOISE_ROUNDS` fits without
    settling a last fit uses the geometric mean of the settings of the last :data:`NOISE_AVERAGE`
    rounds (used and re-estimated), with a warning in ``extra['warnings']`` and in the reason; the
    fit's convergence is then that last fit's. The estimates are stored in the likelihood and
    reported in ``extra`` (``noise_rounds``: the fits after the first; ``noise_history``: the
    settings each used and their re-estimate at its optimum).
    """
    need = likelihood.noise_to_estimate(params.names)
    if need:
        corr, scale = likelihood.correlation, likelihood.sigma_scale
        likelihood.correlation = "none"
        if "sigma_scale" in need:
            likelihood.sigma_scale = [1.0] * len(likelihood.datasets)
        long_sd = likelihood.long_sd_px
        if "long_sd_px" in need:
            likelihood.long_sd_px = [0.0] * len(likelihood.datasets)
        try:
            first = fit_map(LogPosterior(params, likelihood), params, **kw)
        finally:
            likelihood.correlation, likelihood.sigma_scale, likelihood.long_sd_px = corr, scale, long_sd
        if math.isfinite(first.objective):
            likelihood.estimate_noise(first.last_point)
        else:
            if "corr_length_px" in need:
                likelihood.corr_length_px = [0.0] * len(likelihood.datasets)
            if "sigma_scale" in need:
                likelihood.sigma_scale = [1.0] * len(likelihood.datasets)
            if "long_sd_px" in need:
                likelihood.long_sd_px = [0.0] * len(likelihood.datasets)
        # The noise settings only reweight the residuals, so the optimum moves by a fraction of its
        # error bar: the later fits polish from the first one's optimum, whose global stage and
        # multi-start agreement already answered the question of the global mode. The settings are
        # re-estimated at each polished optimum until they settle (a fixed point of curve and noise
        # is a stationary point of their joint likelihood): the first fit's residuals still hold
        # the slow trends a correlated fit removes, and on a clean render they overstate the
        # correlation length by a factor 40.
        n_data = len(likelihood.datasets)

        def pack(values: Mapping[str, Sequence[float]]) -> np.ndarray:
            return np.log(np.maximum(np.concatenate([np.asarray(values[n], float) for n in need]), 1e-300))

        def unpack(x: np.ndarray) -> None:
            for j, name in enumerate(need):
                setattr(likelihood, name, [float(v) for v in np.exp(x[j * n_data:(j + 1) * n_data])])

        rounds, change = 0, math.inf
        evaluations, seconds = first.evaluations["total"], first.time_s
        x0 = np.asarray(first.theta)
        used = pack({name: getattr(likelihood, name) for name in need})
        damping = np.ones_like(used)
        d_prev = None
        history: list[dict[str, Any]] = []
        warnings: list[str] = []
        while True:
            res = fit_map(LogPosterior(params, likelihood), params, **dict(kw, x0=x0, global_maxeval=0, n_starts=1))
            rounds += 1
            evaluations += res.evaluations["total"]
            seconds += res.time_s
            if not (res.converged and math.isfinite(res.objective)):
                break
            for name in need:
                setattr(likelihood, name, None)
            new = likelihood.estimate_noise(res.last_point)
            est = pack(new)
            history.append({"used": {n: list(np.exp(used[j * n_data:(j + 1) * n_data])) for j, n in enumerate(need)},
                            "estimate": {n: list(new[n]) for n in need}})
            d = est - used
            change = float(np.max(np.abs(d)))
            if change < NOISE_RTOL:
                unpack(used)  # the ones this fit used, within NOISE_RTOL
                break
            if rounds >= NOISE_ROUNDS:
                # did not settle: average the last rounds' settings, used and re-estimated, which
                # straddle an oscillation's cycle, and fit once more with them
                tail = history[-NOISE_AVERAGE:]
                logs = [pack(h[k]) for h in tail for k in ("used", "estimate")]
                used = np.mean(logs, axis=0)
                unpack(used)
                kind = "oscillating" if np.any(damping < 1) else "creeping"
                avg = {n: getattr(likelihood, n) for n in need}
                warnings.append(f"the noise settings ({', '.join(need)}) did not settle in {NOISE_ROUNDS} rounds of "
                                f"estimation and fit ({kind}, last change {100 * change:.0f} %); the fit uses their "
                                f"geometric mean over the last {len(tail)} rounds, "
                                + ", ".join(f"{n} {_fmt_list(v)}" for n, v in avg.items()))
                x0 = np.asarray(res.theta)
                res = fit_map(LogPosterior(params, likelihood), params, **dict(kw, x0=x0, global_maxeval=0, n_starts=1))
                evaluations += res.evaluations["total"]
                seconds += res.time_s
                break
            used = used + _noise_step(d, d_prev, damping)
            d_prev = d
            unpack(used)
            x0 = np.asarray(res.theta)
        res.extra["noise_rounds"] = rounds
        res.extra["noise_history"] = history
        if warnings:
            res.extra["warnings"] = res.extra.get("warnings", []) + warnings
            res.reason += "; warning: " + "; ".join(warnings)
        res.evaluations["total"] = evaluations
        res.time_s = seconds
        res.extra["first_stage"] = {"correlation": "none", "objective": first.objective,
                                    "converged": first.converged, "evaluations": first.evaluations["total"],
                                    "agreement": first.agreement, "starts": len(first.starts)}
        res.agreement = first.agreement
        res.starts = first.starts + res.starts
        if res.converged and not first.converged:
            res.converged = False
            res.estimates = None
            res.reason = f"the first (uncorrelated) fit did not converge: {first.reason}"
        elif res.converged:
            res.reason += (f"; {first.agreement} of {len(first.starts)} starts of the first "
                           "(uncorrelated) fit reached its best objective")
    else:
        res = fit_map(LogPosterior(params, likelihood), params, **kw)
    res.extra["likelihood"] = likelihood.settings()
    return res


def identified_laplace_sd(res: FitResult, params: ParameterSet, likelihood: Likelihood,
                          times: Sequence[float]) -> float | None:
    """Laplace sd of ``ln(D t0 + sigma0^2/2)`` (``t0`` the earliest photo time) at the fit's MAP.

    With D and sigma0 both free the Hessian of the MAP's ``(ln D, sigma0)`` is nearly singular
    along the ridge one photo leaves (there the fit has no Laplace covariance at all), so the
    curvature is taken in the sampler's coordinates (:class:`~pipeline.infer.identified.IdentifiedParameterSet`)
    and the variance of ``ln tau`` is the one given sigma0, which one photo leaves to its prior and
    ``ln tau`` hardly depends on (the posterior samples' interval is the full answer). With sigma0
    fixed, the delta method on the Laplace covariance. None where neither is available.
    """
    if "D" not in params.names or "sigma0" not in params or not res.estimates:
        return None
    theta = np.asarray(res.theta, float)
    vals = params.to_dict(theta)
    t0 = min(float(t) for t in times)
    if "sigma0" not in params.names:
        if res.laplace_cov is None:
            return None
        g = np.zeros(params.ndim)  # d ln tau / d theta
        pD = params["D"]
        g[params.names.index("D")] = t0 * (vals["D"] if pD.scale == "log" else 1.0) / mixing_length_sq(
            vals["D"], vals["sigma0"], t0)
        return float(math.sqrt(max(g @ np.asarray(res.laplace_cov) @ g, 0.0)))
    coords = IdentifiedParameterSet(params, t0)
    obj = _Objective(LogPosterior(coords, likelihood), coords)
    H = _hessian(obj, coords.to_unit(coords.from_base(theta)), np.full(coords.ndim, 1e-3))
    if H is None:
        return None
    keep = [i for i in range(coords.ndim) if i != coords.iS]
    Hk = H[np.ix_(keep, keep)]
    try:
        w, V = np.linalg.eigh(Hk)
    except np.linalg.LinAlgError:
        return None
    if not np.all(w > 0):
        return None
    cov = (V / w) @ V.T
    iu = keep.index(coords.iD)
    return float(math.sqrt(cov[iu, iu]) * (coords.upper[coords.iD] - coords.lower[coords.iD]))


# ----------------------------------------------------------------------------- inputs
def read_centerline_csv(path: str | Path, coordinates: str = "seen") -> CenterlineData:
    """Read a centerline CSV (columns :data:`CSV_COLUMNS`, extra columns ignored, ``#`` comments allowed).

    Raises
    ------
    InputError
        Naming the file and line: missing file, empty file, missing columns, wrong column count,
        a non-numeric or non-finite value, fewer than 3 points, or arc length out of order.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise InputError(f"{path}: centerline file not found.") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read centerline file ({exc.__class__.__name__}).") from None
    rows = [(i + 1, line) for i, line in enumerate(text.splitlines()) if line.strip() and not line.lstrip().startswith("#")]
    if not rows:
        raise InputError(f"{path}: empty centerline file (no header, no points).")
    hline, header = rows[0]
    cols = [c.strip() for c in next(csv.reader([header]))]
    # The extraction stage writes sigma_perp_px, the standard error across the beam, which is what
    # the perpendicular-distance likelihood needs; its sigma_x/sigma_y are that error's components
    # (~0 along a horizontal beam), so both standard errors are taken from sigma_perp.
    alias = {}
    if "sx_px" not in cols and "sigma_perp_px" in cols:
        alias = {"sx_px": "sigma_perp_px", "sy_px": "sigma_perp_px"}
    missing = [c for c in CSV_COLUMNS if c not in cols and c not in alias]
    if missing:
        raise InputError(f"{path}:{hline}: header lacks column '{missing[0]}'; expected at least {', '.join(CSV_COLUMNS)}.")
    idx = {c: cols.index(alias.get(c, c)) for c in CSV_COLUMNS}
    if len(rows) < 2:
        raise InputError(f"{path}: centerline file has a header but no points.")
    data = np.empty((len(rows) - 1, len(CSV_COLUMNS)))
    keep = np.ones(len(rows) - 1, bool)
    jf = CSV_COLUMNS.index("flags")
    for k, (lineno, line) in enumerate(rows[1:]):
        fields = next(csv.reader([line]))
        if len(fields) != len(cols):
            raise InputError(f"{path}:{lineno}: expected {len(cols)} comma-separated values, got {len(fields)}.")
        for j, c in enumerate(CSV_COLUMNS):
            raw = fields[idx[c]].strip()
            try:
                data[k, j] = float(raw)
            except ValueError:
                raise InputError(f"{path}:{lineno}: column {c} = {raw!r} is not a number.") from None
        # rows the extraction flagged as not measurements (fit failed, outlier, masked,
        # overlapping branches) are skipped; any other non-finite value is an error
        if math.isfinite(data[k, jf]) and int(data[k, jf]) & FLAG_INVALID:
            keep[k] = False
            continue
        bad = [c for j, c in enumerate(CSV_COLUMNS) if not math.isfinite(data[k, j])]
        if bad:
            raise InputError(f"{path}:{lineno}: column {bad[0]} = {fields[idx[bad[0]]].strip()!r} is not finite.")
    rows = [rows[0]] + [r for r, ok in zip(rows[1:], keep) if ok]
    data = data[keep]
    col = {c: data[:, j] for j, c in enumerate(CSV_COLUMNS)}
    if len(data) < 3:
        raise InputError(f"{path}: a centerline needs at least 3 points, got {len(data)}.")
    bad = np.flatnonzero((col["sx_px"] <= 0) | (col["sy_px"] <= 0))
    if bad.size:
        raise InputError(f"{path}:{rows[1 + bad[0]][0]}: standard errors sx_px, sy_px must be > 0.")
    dec = np.flatnonzero(np.diff(col["s_px"]) < 0)
    if dec.size:
        raise InputError(f"{path}:{rows[2 + dec[0]][0]}: s_px decreases; points must be in beam order from the laser entry.")
    xy = ("x_px", "y_px") if coordinates == "seen" else ("x_undist_px", "y_undist_px")
    pts = np.column_stack((col[xy[0]], col[xy[1]]))
    return CenterlineData(pts, np.column_stack((col["sx_px"], col["sy_px"])), col["s_px"], name=str(path))


def write_centerline_csv(path: str | Path, columns: Mapping[str, np.ndarray]) -> None:
    """Write centerline columns (at least :data:`CSV_COLUMNS`) as CSV, atomically."""
    names = list(CSV_COLUMNS) + [c for c in columns if c not in CSV_COLUMNS]
    n = len(columns["s_px"])
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(names)
            for i in range(n):
                w.writerow([int(columns[c][i]) if c == "flags" else repr(float(columns[c][i])) for c in names])


def elapsed_times(csv_paths: Sequence[str | Path], start_time: str) -> list[float]:
    """Elapsed diffusion time of each photo, s: its EXIF capture time (recorded by ``rrte extract``
    in the centerline's JSON sidecar) minus ``start_time`` (ISO 8601, when the layer was poured)."""
    import datetime as _dt

    try:
        t0 = _dt.datetime.fromisoformat(start_time)
    except ValueError:
        raise InputError(f"fit.start_time = {start_time!r} is not an ISO 8601 date-time (e.g. 2024-03-01T09:00:00).") from None
    out = []
    for p in map(Path, csv_paths):
        side = next((q for q in (p.with_name(p.name + ".json"), p.with_suffix(".json")) if q.is_file()), None)
        stamp = None
        if side is not None:
            try:
                stamp = (json.loads(side.read_text()).get("image") or {}).get("capture_time")
            except (OSError, ValueError):
                raise InputError(f"{side}: sidecar is not valid JSON.") from None
        if not stamp:
            raise InputError(f"{p}: no capture time in its sidecar (the photo had no EXIF time); give fit.times instead.")
        dt = (_dt.datetime.fromisoformat(stamp) - t0).total_seconds()
        if dt < 0:
            raise InputError(f"{p}: captured at {stamp}, before fit.start_time = {start_time}.")
        out.append(dt)
    return out


def _sidecar(csv_path: Path) -> dict | None:
    """The centerline's JSON sidecar (``X.csv.json`` or ``X.json``), if any."""
    for side in (csv_path.with_name(csv_path.name + ".json"), csv_path.with_suffix(".json")):
        if side.is_file():
            try:
                meta = json.loads(side.read_text())
            except (OSError, ValueError):
                raise InputError(f"{side}: sidecar is not valid JSON.") from None
            return meta if isinstance(meta, dict) else {}
    return None


def _experiment_of(csv_path: Path) -> str | None:
    """Experiment name from the centerline's JSON sidecar, if any."""
    meta = _sidecar(csv_path) or {}
    name = meta.get("experiment")
    if isinstance(name, dict):  # the record of pipeline.config.experiment_record
        name = name.get("name")
    cfg = meta.get("config")
    if name is None and isinstance(cfg, dict):
        name = cfg.get("name")
    return None if name is None else str(name)


def check_same_experiment(paths: Sequence[str | Path], config: dict | None = None,
                          config_path: str | Path = "the config") -> None:
    """A time series must be photos of one experiment: sidecar experiment names must agree, and
    (given the config) each sidecar's experiment record must be that config's (name, camera, and
    the sha256 of everything but the fit section)."""
    from ..config import content_sha256, experiment_record

    seen: dict[str, str] = {}
    for p in paths:
        name = _experiment_of(Path(p))
        if name is not None:
            seen.setdefault(name, str(p))
    if len(seen) > 1:
        (a, pa), (b, pb) = list(seen.items())[:2]
        raise InputError(f"{pb}: belongs to experiment '{b}' but {pa} to '{a}'; a time series must come from one experiment.")
    if config is None:
        return
    want = experiment_record(config)
    for p in paths:
        rec = (_sidecar(Path(p)) or {}).get("experiment")
        if not isinstance(rec, dict):
            continue  # no record (older sidecar, or a centerline from elsewhere)
        # the config is named once, in the sentence's first half: the message stays one readable line
        again = "extract it again with this config, or fit with the one it was extracted with"
        if rec.get("name") != want["name"]:
            raise InputError(f"{p}: was extracted for experiment '{rec.get('name')}' but {config_path} describes "
                             f"'{want['name']}'; {again}.")
        if content_sha256(rec.get("camera")) != content_sha256(want["camera"]):
            raise InputError(f"{p}: was extracted with another camera section than {config_path}'s; {again}.")
        if rec.get("config_sha256") != want["config_sha256"]:
            raise InputError(f"{p}: was extracted with another config than {config_path} (the sha256 of "
                             f"everything but its fit section differs); {again}.")


def load_inference_config(path: str | Path) -> tuple[dict, dict]:
    """Load a config with a ``fit`` section; return ``(full config, fit section with defaults)``.

    The whole file is validated by :mod:`pipeline.config` (configs/schema.json includes
    :data:`FIT_SCHEMA`); the fit section's defaults are then filled by :func:`validate_fit_section`.
    """
    from .. import config as cfgmod

    path = Path(path)
    data, root = cfgmod.read_yaml(path)
    if not isinstance(data, dict):
        raise InputError(f"{path}: a config must be a YAML mapping of keys to values.")
    if "fit" not in data:
        raise InputError(f"{path}: missing the 'fit' section (fit.parameters with a prior and bounds per parameter).")
    cfg = cfgmod.finish(cfgmod.validate(data, str(path), root), path, root)
    fit_section = validate_fit_section(cfg["fit"], str(path), root)
    cfg["fit"] = fit_section
    _check_bounds_in_table(cfg, fit_section, str(path))
    return cfg, fit_section


def _check_bounds_in_table(cfg: dict, fs: dict, source: str) -> None:
    """A fitted ``w_bottom`` must stay inside the index table's w range: its bounds are checked
    here, once, rather than met as an error in the middle of a fit."""
    if cfg["medium"]["model"] not in ("series", "erf", "fick") or fs.get("profile") == "spline":
        return
    table = index_table.from_medium(cfg["medium"])
    for name, p in (fs.get("parameters") or {}).items():
        if name != "w_bottom" and not name.startswith("w_bottom_"):
            continue
        for end in ("lower", "upper"):
            v = p.get(end) if isinstance(p, dict) else None
            if isinstance(v, (int, float)) and not table.covers(v):
                raise InputError(f"{source}: fit.parameters.{name}.{end} = {v:g} is outside the index table's w range "
                                 f"{table.w_min:g}..{table.w_max:g} ({table.source}).")


def validate_fit_section(section: Any, source: str = "<config>", root: Any = None) -> dict:
    """Validate a ``fit`` section against :data:`FIT_SCHEMA` and fill its defaults."""
    from .. import config as cfgmod

    v = jsonschema.Draft202012Validator(FIT_SCHEMA)
    errs = sorted(v.iter_errors(section), key=lambda e: len(e.absolute_path))
    if errs:
        e = errs[0]
        keypath = ["fit"] + list(e.absolute_path)
        line = cfgmod._line_of(root, keypath) if root is not None else None
        where = f"{source}:{line}" if line else source
        kp = ".".join(map(str, keypath))
        if e.validator == "additionalProperties":
            extra = sorted(set(e.instance) - set(e.schema.get("properties", {})))
            msg = f"unknown key '{extra[0]}' in {kp}; allowed keys are {', '.join(sorted(e.schema.get('properties', {})))}"
        elif e.validator == "enum":
            msg = f"{kp} = {e.instance!r} must be one of {', '.join(map(str, e.schema['enum']))}"
        else:
            msg = f"{kp}: {e.message}"
        raise InputError(f"{where}: {msg}.")
    out = json.loads(json.dumps(section))
    for key in ("likelihood", "optimizer", "sampler"):
        sub = out.setdefault(key, {})
        for k, spec in FIT_SCHEMA["properties"][key]["properties"].items():
            sub.setdefault(k, spec.get("default"))
    return out


def get_forward_model(config: dict) -> Callable[[Mapping[str, float], int], np.ndarray]:
    """``pipeline.infer.forward.build_forward_model(config)``, imported lazily (built by another stage)."""
    import importlib

    try:
        forward = importlib.import_module("pipeline.infer.forward")
    except ModuleNotFoundError as exc:
        if exc.name == "pipeline.infer.forward":
            raise NotBuiltError("rrte fit: the physical forward model (pipeline.infer.forward.build_forward_model) is not built yet.") from None
        raise
    build = getattr(forward, "build_forward_model", None)
    if build is None:
        raise NotBuiltError("rrte fit: pipeline.infer.forward has no build_forward_model(config) yet.")
    return build(config)


def _sidecar_of(csv_path: Path) -> Path | None:
    """The centerline's JSON sidecar (``X.csv.json`` or ``X.json``), if there is one."""
    return next((q for q in (csv_path.with_name(csv_path.name + ".json"), csv_path.with_suffix(".json"))
                 if q.is_file()), None)


def attach_camera_poses(cfg: dict, csv_paths: Sequence[str | Path]) -> None:
    """With ``camera.pose: markers``, put the camera pose of each photo into ``cfg['fit']['camera_poses']``.

    ``rrte extract`` solved each photo's pose from its markers and wrote it (with its covariance
    and the marker corners) into the centerline's sidecar. ``camera.marker_pose: per_photo`` uses
    those poses; ``shared`` solves one pose from the corners of all photos together (a camera that
    did not move between them). Each entry: ``rvec``, ``tvec`` and their 6x6 ``covariance``.

    Raises
    ------
    InputError
        A centerline without a sidecar, or whose sidecar has no marker pose.
    """
    cam_sec = cfg.get("camera") or {}
    if cam_sec.get("pose") != "markers":
        return
    from ..measure.markers import solve_pnp
    from ..optics.camera import camera_from_config

    found = []
    for p in map(Path, csv_paths):
        side = _sidecar_of(p)
        if side is None:
            raise InputError(f"{p}: has no JSON sidecar; camera.pose = 'markers' needs the pose rrte extract solved "
                             "from the photo's markers (extract it with this config).")
        try:
            info = json.loads(side.read_text()).get("pose_from_markers")
        except (OSError, ValueError, AttributeError):
            raise InputError(f"{side}: sidecar is not valid JSON.") from None
        if not info or "covariance" not in info:
            raise InputError(f"{side}: has no marker pose (pose_from_markers); extract {p.name} again with "
                             "camera.pose: markers and this rrte version.")
        found.append(info)
    from .forward import CAMERA_INTRINSICS, lens_axes

    cam = camera_from_config(cam_sec)
    points = [(np.asarray(f["object_points"], float), np.asarray(f["image_points"], float)) for f in found]
    if cam_sec.get("marker_pose") == "shared" and found:
        points = [(np.vstack([o for o, _ in points]), np.vstack([i for _, i in points]))]
    sd = (cfg.get("fit") or {}).get("camera_intrinsics_sd") or {}
    axes = lens_axes((cfg.get("fit") or {}).get("camera_lens"))
    poses = []
    for O, P in points:
        rvec, tvec, cov, _, _ = solve_pnp(O, P, cam, "camera.pose: markers")
        # how the pose re-solved from the same corners moves per standard error of each intrinsic
        # (columns: CAMERA_INTRINSICS, then the calibration covariance's axes, forward.CAMERA_LENS)
        moves = [_moved_intrinsics(cam, name, float(sd[name])) if sd.get(name) else None for name in CAMERA_INTRINSICS]
        moves += [_moved_lens(cam, axes[:, j]) if axes[:, j].any() else None for j in range(axes.shape[1])]
        coupling = np.zeros((6, len(moves)))
        for j, moved in enumerate(moves):
            if moved is not None:
                r2, t2, _, _, _ = solve_pnp(O, P, moved, "camera.pose: markers")
                coupling[:, j] = np.r_[r2 - rvec, t2 - tvec]
        poses.append({"rvec": rvec.tolist(), "tvec": tvec.tolist(), "covariance": cov.tolist(),
                      "coupling": coupling.tolist()})
    cfg.setdefault("fit", {})["camera_poses"] = poses


def _moved_intrinsics(cam, name: str, delta: float):
    """A copy of ``cam`` with one of :data:`CAMERA_INTRINSICS` moved by ``delta`` (fy moves with fx),
    as the forward model moves it."""
    from ..optics.camera import Camera

    K, dist = cam.K.copy(), cam.dist.copy() if cam.dist.size else np.zeros(5)
    if name == "fx":
        K[1, 1] *= 1.0 + delta / K[0, 0]
        K[0, 0] += delta
    elif name == "cx":
        K[0, 2] += delta
    elif name == "cy":
        K[1, 2] += delta
    else:
        dist[0] += delta
    return Camera(K, dist, cam.rvec, cam.tvec, cam.width, cam.height)


def _moved_lens(cam, e: np.ndarray):
    """A copy of ``cam`` with (fx, fy, cx, cy, k1, k2, p1, p2, k3) moved by ``e``, as the forward
    model moves it for ``camera_lens_*``."""
    from ..optics.camera import Camera

    K, dist = cam.K.copy(), np.zeros(max(cam.dist.size, 5))
    dist[:cam.dist.size] = cam.dist
    K[0, 0] += e[0]
    K[1, 1] += e[1]
    K[0, 2] += e[2]
    K[1, 2] += e[3]
    dist[:5] += e[4:9]
    return Camera(K, dist, cam.rvec, cam.tvec, cam.width, cam.height)


def camera_setup(cfg: dict, fs: dict, csv_paths: Sequence[str | Path]) -> None:
    """Everything the fit needs to know about the camera, before its parameters are built.

    * the calibration's uncertainty: the principal axes of its full covariance
      (``fit.camera_lens``) where the camera file has one, else its standard errors
      (``fit.camera_intrinsics_sd``);
    * with ``camera.pose: markers``, each photo's pose (:func:`attach_camera_poses`);
    * with ``fit.camera_uncertainty``, the camera nuisance parameters of
      :mod:`pipeline.infer.forward` added to ``fit.parameters`` (N(0, 1) in standard errors,
      bounds +-4): those whose one standard error moves the predicted beam of some photo by at
      least ``fit.camera_min_shift_px`` (RMS over the beam, at the config's medium), unless
      ``fit.parameters`` names them itself. Pose components are per photo (``_k``) when each
      photo has its own pose.
    """
    from ..measure.calibration import read_covariance, read_standard_errors
    from .forward import CAMERA_INTRINSICS, CAMERA_LENS, CAMERA_POSE

    cal = (cfg.get("camera") or {}).get("calibration_file")
    sd = read_standard_errors(cal) if cal else {}
    full = read_covariance(cal) if cal else None
    fs.pop("camera_lens", None)
    if full is not None:
        lam, V = np.linalg.eigh(full[1])
        order = [i for i in np.argsort(lam)[::-1] if lam[i] > 0]
        fs["camera_lens"] = {"names": full[0], "axes": (V[:, order] * np.sqrt(lam[order])).tolist()}
        sd = {}  # the full covariance replaces the separate standard errors
    fs["camera_intrinsics_sd"] = {n: sd[n] for n in CAMERA_INTRINSICS if n in sd}
    cfg["fit"] = fs
    attach_camera_poses(cfg, csv_paths)
    if not fs.get("camera_uncertainty"):
        return
    fm = get_forward_model(cfg)
    n_photos = len(fs.get("times") or [cfg["medium"]["time"]])
    per_photo = len(fm.cams) > 1
    names = [f"camera_{n}" for n in fs["camera_intrinsics_sd"]]
    names += list(CAMERA_LENS[:len((fs.get("camera_lens") or {}).get("axes", [[]])[0])])
    if cfg["camera"].get("pose") == "markers":
        names += [f"{p}_{k}" for p in CAMERA_POSE for k in range(n_photos)] if per_photo else list(CAMERA_POSE)
    if not names:
        raise InputError("fit.camera_uncertainty: the camera has no known uncertainty (give camera.calibration_file "
                         "from rrte calibrate, or camera.pose: markers).")
    base = [np.asarray(fm({}, k)) for k in range(n_photos)]
    threshold = float(fs.get("camera_min_shift_px", 0.01))
    for name in names:
        if name in fs["parameters"]:
            continue
        photos = [int(name.rsplit("_", 1)[1])] if per_photo and name.startswith("camera_pose_") else range(n_photos)
        shift = 0.0
        for k in photos:
            moved = np.asarray(fm({name: 1.0}, k))
            if len(moved) == len(base[k]) and len(moved):
                shift = max(shift, float(np.sqrt(np.mean(np.sum((moved - base[k]) ** 2, axis=1)))))
        if shift >= threshold:
            fs["parameters"][name] = {"prior": "normal", "mu": 0.0, "sigma": 1.0, "lower": -4.0, "upper": 4.0,
                                      "unit": "sd"}


def build_problem(csv_paths: Sequence[str | Path], config_path: str | Path,
                  forward: Callable | None = None) -> tuple[dict, dict, ParameterSet, Likelihood]:
    """Read inputs and assemble ``(config, fit section, parameters, likelihood)`` for the CLI."""
    cfg, fs = load_inference_config(config_path)
    ParameterSet.from_config(fs["parameters"])  # the user's parameters checked before any work
    lk = fs["likelihood"]
    check_same_experiment(csv_paths, cfg, config_path)
    datasets = [read_centerline_csv(p, lk["coordinates"]) for p in csv_paths]
    if fs.get("times") is None and fs.get("start_time"):
        fs["times"] = elapsed_times(csv_paths, fs["start_time"])
        cfg["fit"] = fs
    if fs.get("times") is not None and len(fs["times"]) != len(csv_paths):
        raise InputError(f"{config_path}: fit.times has {len(fs['times'])} entries but {len(csv_paths)} "
                         "centerline files were given (one elapsed time per photo, in the same order).")
    if forward is None:
        camera_setup(cfg, fs, csv_paths)
    params = ParameterSet.from_config(fs["parameters"])
    if forward is None:
        forward = get_forward_model(cfg)
    like = Likelihood(datasets, forward, noise=lk["noise"], nu=lk["nu"], correlation=lk["correlation"],
                      corr_length_px=lk["corr_length_px"], sigma_scale=lk["sigma_scale"], window_back_px=lk["window_back_px"],
                      window_factor=lk["window_factor"], window_fwd_px=lk["window_fwd_px"],
                      first_window=lk["first_window"],
                      long_sd_px=lk["long_sd_px"] if lk["noise"] == "gaussian" else 0.0, long_knot_px=lk["long_knot_px"])
    return cfg, fs, params, like


# ----------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``rrte fit``."""
    parser.add_argument("centerlines", nargs="+", metavar="CENTERLINE.csv",
                        help="centerline CSV(s); several are photos of one experiment (shared physics, per-photo nuisance)")
    parser.add_argument("-c", "--config", required=True, help="YAML config with a fit section")
    parser.add_argument("-o", "--output", required=True, help="fit JSON to write")
    parser.add_argument("--global-alg", choices=GLOBAL_ALGS, default=None, help="override fit.optimizer.global")
    parser.add_argument("--local-alg", choices=LOCAL_ALGS, default=None, help="override fit.optimizer.local")
    parser.add_argument("--n-starts", type=int, default=None, help="override fit.optimizer.n_starts")
    parser.add_argument("--maxeval", type=int, default=None, help="override fit.optimizer.maxeval")
    parser.add_argument("--seed", type=int, default=None, help="override fit.optimizer.seed")


def optimizer_kwargs(fs: dict, args: argparse.Namespace | None = None) -> dict:
    """Optimiser settings from the fit section, with command-line overrides."""
    o = fs["optimizer"]
    kw = {"global_alg": o["global"], "local_alg": o["local"], "n_starts": o["n_starts"],
          "maxeval": o["maxeval"], "seed": o["seed"]}
    if args is not None:
        for a, k in (("global_alg", "global_alg"), ("local_alg", "local_alg"), ("n_starts", "n_starts"),
                     ("maxeval", "maxeval"), ("seed", "seed")):
            if getattr(args, a, None) is not None:
                kw[k] = getattr(args, a)
    if kw["n_starts"] < 1 or kw["maxeval"] < 1:
        raise InputError("fit.optimizer: n_starts and maxeval must be >= 1.")
    return kw


def _fit_command_fit(cfg: dict, fs: dict, params: ParameterSet, like: Likelihood,
                     args: argparse.Namespace) -> FitResult:
    """The MAP fit of ``rrte fit``; with ``fit.image_offsets`` (default) corrected for the offset of
    the beam image's centre from the central ray and fitted again (:mod:`pipeline.infer.image_offset`)."""
    from .image_offset import map_fit

    return map_fit(cfg, fs, params, like, args.centerlines, optimizer_kwargs(fs, args))


def command(args: argparse.Namespace) -> int:
    """``rrte fit``: MAP fit of one or several centerlines; writes fit JSON; 0 if converged, else 1."""
    check_writable(args.output)
    cfg, fs, params, like = build_problem(args.centerlines, args.config)
    res = _fit_command_fit(cfg, fs, params, like, args)
    times = photo_times(cfg)
    res.identified = identified_from_fit(np.asarray(res.theta), params, times,
                                         identified_laplace_sd(res, params, like, times))
    res.extra["inputs"] = [str(p) for p in args.centerlines]
    res.extra["config"] = str(args.config)
    res.index_table = index_table.from_medium(cfg["medium"]).record()
    res.write_json(args.output)
    state = "converged" if res.converged else "NOT converged"
    print(f"rrte fit: {state} ({res.reason}); -log posterior {res.objective:.6g}, "
          f"{res.evaluations['total']} evaluations, {res.time_s:.2f} s -> {args.output}")
    return 0 if res.converged else 1
