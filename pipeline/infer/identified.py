"""What one photo identifies, and sampler coordinates along it (issue 17).

In the profile models of :mod:`pipeline.physics.diffusion` a photo taken ``t`` after pouring sees
D and the initial mixing width sigma0 only through the mixing length squared

    tau(t) = D t + sigma0^2 / 2        (m^2; the Gaussian variance of the diffused step is 2 tau)

(``diffusion.SeriesIndexProfile``: ``tau = D * time + 0.5 * sigma0**2``). One photo therefore
constrains ``tau`` (with h0, w_bottom and the nuisance parameters), not D and sigma0 apart: its
posterior is the prior restricted to the curve ``tau = const``, which in the fit's coordinates
``(ln D, sigma0)`` is a thin, curved ridge, ``ln D = ln(tau - sigma0^2 / 2) - ln t``. emcee's
ensemble moves propose along straight lines between walkers and crawl along such a ridge: a
single photo with sigma0 free stopped at the 20 000-step cap after 43 tau (issue 17).

:class:`IdentifiedParameterSet` lets the sampler move in ``(ln tau(t_ref), sigma0, the rest)``
instead: ``ln tau`` is as narrow as the data make it and nearly independent of sigma0, which one
photo leaves to its prior, so the posterior is close to a product of a narrow and a wide factor
that the moves cross in a few steps. D and sigma0 are mapped back for the likelihood and in every
output, and the prior density carries the Jacobian of the change of coordinates, so the target is
exactly the posterior of the original parametrisation (tests/test_sample.py samples the prior
alone and compares it with the prior of D and sigma0 by KS tests).

For several photos :func:`sampler_parameters` uses ``t_ref`` = the earliest photo's time (see
its docstring). :func:`identified_summary` and :func:`identified_from_fit` state ``tau`` of each
photo with its intervals, from posterior samples or from the MAP and its Laplace covariance.
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np

from ..errors import InputError
from .priors import Parameter, ParameterSet

#: The identified combination, as fit.json and posterior.json name it, and its unit.
NAME = "D t + sigma0^2/2"
UNIT = "m^2"


def mixing_length_sq(D: np.ndarray | float, sigma0: np.ndarray | float, t: float) -> np.ndarray | float:
    """``D t + sigma0^2 / 2`` (m^2): what a photo at elapsed time ``t`` (s) constrains."""
    return D * t + 0.5 * np.square(sigma0)


def photo_times(cfg: Mapping[str, Any]) -> list[float]:
    """Elapsed time of each photo, s: ``fit.times``, else the config's ``medium.time`` (as the forward model)."""
    fit = cfg.get("fit") or {}
    return [float(t) for t in (fit.get("times") or [cfg["medium"]["time"]])]


class IdentifiedParameterSet:
    """A :class:`~pipeline.infer.priors.ParameterSet` whose D coordinate is ``ln(D t_ref + sigma0^2 / 2)``.

    The free vector ``z`` is the base set's internal vector ``y`` with ``y_D`` (``ln D`` or ``D``)
    replaced by ``u = ln tau``; sigma0 and every other coordinate are the base set's. The class
    offers what the sampler and :class:`~pipeline.infer.likelihood.LogPosterior` use of a
    parameter set (``ndim``, ``names``, ``free``, ``parameters``, ``lower``, ``upper``,
    ``in_bounds``, ``log_prior``, ``to_dict``, ``physical``, ``sample_prior``), all of them
    meaning the same physical values as the base set's; ``lower`` and ``upper`` bound ``u`` by the
    base box's corners, ``in_bounds`` and ``log_prior`` also hold D inside its own bounds.

    Parameters
    ----------
    base : ParameterSet
        With D and sigma0 both free.
    t_ref : float
        The photo time of the coordinate, s (> 0).
    """

    def __init__(self, base: ParameterSet, t_ref: float):
        if "D" not in base.names or "sigma0" not in base.names:
            raise InputError("fit.parameters: sampling along D t + sigma0^2/2 needs both D and sigma0 free.")
        if not t_ref > 0:
            raise InputError(f"fit.times: the photo time of the identified combination must be > 0 s, got {t_ref}.")
        self.base = base
        self.t_ref = float(t_ref)
        self.iD = base.names.index("D")
        self.iS = base.names.index("sigma0")
        pD, pS = base["D"], base["sigma0"]
        lo = mixing_length_sq(pD.lower, max(pS.lower, 0.0), self.t_ref)
        hi = mixing_length_sq(pD.upper, max(abs(pS.lower), abs(pS.upper)), self.t_ref)
        if not lo > 0:
            raise InputError(f"{pD.key}: D t + sigma0^2/2 must be > 0 on the whole prior box "
                             "(a lower bound of D above 0, or of sigma0).")
        self.lower = base.lower.copy()
        self.upper = base.upper.copy()
        self.lower[self.iD], self.upper[self.iD] = math.log(lo), math.log(hi)
        self._log_D = pD.scale == "log"

    # ------------------------------------------------------------------ what a ParameterSet offers
    @property
    def free(self) -> list[Parameter]:
        return self.base.free

    @property
    def parameters(self) -> list[Parameter]:
        return self.base.parameters

    @property
    def ndim(self) -> int:
        return self.base.ndim

    @property
    def names(self) -> list[str]:
        """The physical parameters the outputs report (the base set's)."""
        return self.base.names

    @property
    def all_names(self) -> list[str]:
        return self.base.all_names

    @property
    def coordinates(self) -> list[str]:
        """What each component of the sampler's vector is."""
        out = [f"ln {p.name}" if p.scale == "log" else p.name for p in self.base.free]
        out[self.iD] = f"ln(D t_ref + sigma0^2/2), t_ref = {self.t_ref:g} s"
        return out

    def __getitem__(self, name: str) -> Parameter:
        return self.base[name]

    def __contains__(self, name: str) -> bool:
        return name in self.base

    # ------------------------------------------------------------------ the change of coordinates
    def _D_of(self, z: np.ndarray) -> np.ndarray:
        sigma0 = self.base.free[self.iS].from_internal(z[..., self.iS])
        return (np.exp(z[..., self.iD]) - 0.5 * np.square(sigma0)) / self.t_ref

    def to_base(self, z: np.ndarray) -> np.ndarray:
        """Sampler vector(s) ``(..., ndim)`` -> the base set's internal vector(s); NaN where D <= 0 on log scale."""
        z = np.asarray(z, float)
        y = np.array(z, float, copy=True)
        D = self._D_of(z)
        with np.errstate(invalid="ignore", divide="ignore"):
            y[..., self.iD] = np.where(D > 0, np.log(np.where(D > 0, D, 1.0)), np.nan) if self._log_D else D
        return y

    def from_base(self, y: np.ndarray) -> np.ndarray:
        """The base set's internal vector(s) -> sampler vector(s)."""
        y = np.asarray(y, float)
        z = np.array(y, float, copy=True)
        D = self.base.free[self.iD].from_internal(y[..., self.iD])
        sigma0 = self.base.free[self.iS].from_internal(y[..., self.iS])
        z[..., self.iD] = np.log(mixing_length_sq(D, sigma0, self.t_ref))
        return z

    def log_jacobian(self, z: np.ndarray) -> float:
        """``ln |d y / d z|``: only ``y_D`` depends on ``u``, so the determinant is ``d y_D / d u``
        ``= tau / t_ref`` (divided by D when y_D = ln D)."""
        z = np.asarray(z, float)
        out = z[self.iD] - math.log(self.t_ref)
        if self._log_D:
            out -= math.log(float(self._D_of(z)))
        return float(out)

    # ------------------------------------------------------------------ prior and mapping
    def in_bounds(self, z: np.ndarray) -> bool:
        """Inside the sampler's box, with D (and everything else) inside its own bounds."""
        z = np.asarray(z, float)
        if not (np.all(z >= self.lower) and np.all(z <= self.upper)):
            return False
        y = self.to_base(z)
        return bool(np.all(np.isfinite(y)) and self.base.in_bounds(y))

    def log_prior(self, z: np.ndarray) -> float:
        """Log prior density of the sampler vector: the base prior at the mapped point plus the log Jacobian."""
        z = np.asarray(z, float)
        if not np.all(np.isfinite(z)) or not self.in_bounds(z):
            return -math.inf
        lp = self.base.log_prior(self.to_base(z))
        return lp + self.log_jacobian(z) if math.isfinite(lp) else -math.inf

    def to_dict(self, z: np.ndarray) -> dict[str, float]:
        """Sampler vector -> dict of physical values (fixed ones included)."""
        return self.base.to_dict(self.to_base(z))

    def from_dict(self, values: Mapping[str, float]) -> np.ndarray:
        """Dict of physical values -> sampler vector."""
        return self.from_base(self.base.from_dict(values))

    def physical(self, samples: np.ndarray) -> np.ndarray:
        """Sampler vectors ``(..., ndim)`` -> physical values of the free parameters (D and sigma0 included)."""
        return self.base.physical(self.to_base(samples))

    def sample_prior(self, n: int, rng: np.random.Generator | int | None = None) -> np.ndarray:
        """``n`` prior draws as sampler vectors."""
        return self.from_base(self.base.sample_prior(n, rng))

    def spec(self) -> dict[str, dict[str, Any]]:
        return self.base.spec()

    def to_unit(self, z: np.ndarray) -> np.ndarray:
        """Sampler vector -> the unit cube of its box (as ParameterSet.to_unit, for the fit's Hessian)."""
        return (np.asarray(z, float) - self.lower) / (self.upper - self.lower)

    def from_unit(self, u: np.ndarray) -> np.ndarray:
        """Unit cube of the box -> sampler vector."""
        return self.lower + np.asarray(u, float) * (self.upper - self.lower)

    def cov_from_base(self, y: np.ndarray, cov: np.ndarray) -> np.ndarray:
        """A covariance of the base coordinates at ``y`` (e.g. the fit's Laplace one) carried to the
        sampler's by the Jacobian ``d z / d y`` (only the ``u`` row differs from the identity)."""
        y = np.asarray(y, float)
        J = np.eye(self.ndim)
        D = float(self.base.free[self.iD].from_internal(y[self.iD]))
        pS = self.base.free[self.iS]
        sigma0 = float(pS.from_internal(y[self.iS]))
        tau = float(mixing_length_sq(D, sigma0, self.t_ref))
        dD = D if self._log_D else 1.0  # dD / dy_D
        ds = sigma0 if pS.scale == "log" else 1.0  # dsigma0 / dy_S
        J[self.iD, :] = 0.0
        J[self.iD, self.iD] = self.t_ref * dD / tau
        J[self.iD, self.iS] = sigma0 * ds / tau
        return J @ np.asarray(cov, float) @ J.T

    def describe(self) -> dict[str, Any]:
        """JSON-ready description for the posterior summary."""
        return {"parametrisation": "identified", "t_ref_s": self.t_ref, "coordinates": self.coordinates,
                "note": "tau and ess of D are those of ln(D t_ref + sigma0^2/2), the coordinate sampled in its place"}


def sampler_parameters(params: ParameterSet, times: Sequence[float]) -> ParameterSet | IdentifiedParameterSet:
    """The coordinates ``rrte sample`` moves in: :class:`IdentifiedParameterSet` at the earliest photo
    time when D and sigma0 are both free, else ``params`` itself.

    With one photo that is the ridge the data leave. With several photos the data fix D and
    sigma0 apart and both coordinates mix alike (toy series at 1 and 2 days, docs/single_photo.md:
    largest tau 21 steps here, 23 in ``(ln D, sigma0)``); one rule for both keeps photos taken
    close together in time, whose posterior is nearly the one-photo ridge again, in the
    coordinates that mix along it.
    """
    if "D" in params.names and "sigma0" in params.names:
        return IdentifiedParameterSet(params, min(float(t) for t in times))
    return params


def _interval(x: np.ndarray, t: float) -> dict[str, Any]:
    q = np.percentile(x, (2.5, 16.0, 50.0, 84.0, 97.5))
    return {"name": NAME, "t_s": t, "median": float(q[2]), "q68": [float(q[1]), float(q[3])],
            "q95": [float(q[0]), float(q[4])], "unit": UNIT}


def identified_summary(values: Mapping[str, np.ndarray], times: Sequence[float]) -> dict[str, Any] | None:
    """``D t + sigma0^2/2`` of the earliest photo from posterior samples (arrays of D and sigma0):
    ``{name, t_s, median, q68, q95, unit}``, with ``per_photo`` (the same for every photo) when
    there are several; None without D and sigma0."""
    if "D" not in values or "sigma0" not in values:
        return None
    D, s = np.asarray(values["D"], float), np.asarray(values["sigma0"], float)
    per = [_interval(mixing_length_sq(D, s, float(t)), float(t)) for t in times]
    out = dict(min(per, key=lambda d: d["t_s"]))
    if len(per) > 1:
        out["per_photo"] = per
    out["method"] = "posterior samples"
    return out


def identified_from_fit(theta: np.ndarray, params: ParameterSet, times: Sequence[float],
                        sd_ln_tau: float | None) -> dict[str, Any] | None:
    """``D t + sigma0^2/2`` of the earliest photo at the MAP ``theta`` (the base set's internal
    coordinates), with the Laplace intervals ``exp(+-z sd)`` of ``ln tau`` (None without ``sd_ln_tau``,
    the sd of ``ln tau`` at the earliest time, e.g. from :func:`pipeline.infer.fit.identified_laplace_sd`).

    ``ln tau`` rather than ``tau``: the intervals stay positive. A later photo's ``ln tau_k`` moves
    by ``(D t_k / tau_k) / (D t_0 / tau_0)`` times as much when D moves at fixed sigma0. Same keys
    as :func:`identified_summary`."""
    if "D" not in params or "sigma0" not in params:
        return None
    vals = params.to_dict(theta)
    t0 = min(float(t) for t in times)
    share0 = vals["D"] * t0 / float(mixing_length_sq(vals["D"], vals["sigma0"], t0))
    per = []
    for t in map(float, times):
        tau = float(mixing_length_sq(vals["D"], vals["sigma0"], t))
        d = {"name": NAME, "t_s": t, "median": tau, "q68": None, "q95": None, "unit": UNIT}
        if sd_ln_tau is not None and math.isfinite(sd_ln_tau):
            sd = sd_ln_tau * (vals["D"] * t / tau) / share0
            d["q68"] = [tau * math.exp(-sd), tau * math.exp(sd)]
            d["q95"] = [tau * math.exp(-1.959964 * sd), tau * math.exp(1.959964 * sd)]
        per.append(d)
    out = dict(min(per, key=lambda d: d["t_s"]))
    if len(per) > 1:
        out["per_photo"] = per
    out["method"] = "MAP, Laplace interval of ln tau given sigma0"
    return out
