"""Parameter specifications and priors for the inference stage (issue 5).

A :class:`Parameter` carries a name, a unit, finite bounds, a prior and the coordinate in which
the optimiser and the sampler move (``scale``: ``linear`` or ``log``). A :class:`ParameterSet`
maps between the vector of free parameters (in those internal coordinates) and a dict of named
physical values (fixed parameters included), evaluates the log prior in the internal coordinates
(with the Jacobian of the log map, so that a posterior sampled in ``log x`` is the posterior of
``x``), draws from the prior and maps the box of bounds onto the unit cube for NLopt.

Prior conventions
-----------------
``uniform``     flat in ``x`` on ``[lower, upper]``.
``loguniform``  flat in ``ln x`` on ``[lower, upper]`` (``lower > 0``).
``normal``      ``N(mu, sigma)`` truncated to the bounds.
``lognormal``   ``ln x ~ N(ln mu, sigma)`` truncated to the bounds: ``mu`` is the median in the
                parameter's own unit, ``sigma`` the standard deviation of ``ln x`` (dimensionless).

Bounds are always finite (NLopt's global algorithms need them, REFERENCES.md 5 [NLopt]), and a
config whose bounds leave less than :data:`MIN_PRIOR_MASS` of the prior inside them is refused:
such a prior says the parameter is almost surely outside the range the fit may explore.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping

import numpy as np
from scipy import special, stats

from .. import config
from ..errors import InputError

PRIORS = ("uniform", "normal", "lognormal", "loguniform")
SCALES = ("linear", "log")
#: Smallest prior probability the bounds must contain (issue 5, "bounds exclude the prior mass").
MIN_PRIOR_MASS = 1e-3

#: JSON Schema of one ``fit.parameters`` entry: the one in configs/schema.json (its single source).
PARAMETER_SCHEMA: dict = config.schema()["properties"]["fit"]["properties"]["parameters"]["additionalProperties"]


def _phi(x: float) -> float:
    return 0.5 * special.erfc(-x / math.sqrt(2.0))


@dataclass
class Parameter:
    """One model parameter with bounds, a prior and an internal coordinate.

    Parameters
    ----------
    name : str
        Name used by the forward model and in the outputs.
    unit : str
        Unit of the physical value (SI unless the name says otherwise, e.g. ``s_extra_px``).
    lower, upper : float
        Finite bounds in the physical unit.
    prior : {'uniform', 'normal', 'lognormal', 'loguniform'}
        Prior family (see the module docstring for the conventions).
    mu, sigma : float, optional
        Prior location and width for ``normal`` and ``lognormal``.
    fixed : float or None
        If given, the parameter is held at this value and is not part of the free vector.
    scale : {'linear', 'log'}
        Internal coordinate: ``log`` moves in ``ln x`` (needs ``lower > 0``).
    key : str
        Where the spec came from, for error messages (e.g. ``fit.parameters.D``).
    """

    name: str
    unit: str = ""
    lower: float = -math.inf
    upper: float = math.inf
    prior: str = "uniform"
    mu: float | None = None
    sigma: float | None = None
    fixed: float | None = None
    scale: str = "linear"
    key: str = field(default="", repr=False)

    def __post_init__(self) -> None:
        key = self.key or self.name
        self.key = key
        if self.prior not in PRIORS:
            raise InputError(f"{key}.prior = {self.prior!r} must be one of {', '.join(PRIORS)}.")
        if self.scale not in SCALES:
            raise InputError(f"{key}.scale = {self.scale!r} must be one of {', '.join(SCALES)}.")
        try:
            self.lower, self.upper = float(self.lower), float(self.upper)
        except (TypeError, ValueError):
            raise InputError(f"{key}: bounds must be numbers, got [{self.lower!r}, {self.upper!r}].") from None
        if not (math.isfinite(self.lower) and math.isfinite(self.upper)):
            raise InputError(f"{key}: bounds [{self.lower}, {self.upper}] must be finite (the global optimiser needs a box).")
        if not self.lower < self.upper:
            raise InputError(f"{key}: lower bound {self.lower} must be below upper bound {self.upper}.")
        if (self.scale == "log" or self.prior in ("loguniform", "lognormal")) and self.lower <= 0:
            raise InputError(f"{key}: a {self.prior} prior or log scale needs lower > 0, got lower = {self.lower}.")
        if self.prior in ("normal", "lognormal"):
            if self.mu is None or self.sigma is None:
                raise InputError(f"{key}: a {self.prior} prior needs both mu and sigma.")
            self.mu, self.sigma = float(self.mu), float(self.sigma)
            if not self.sigma > 0:
                raise InputError(f"{key}.sigma = {self.sigma} must be > 0.")
            if self.prior == "lognormal" and not self.mu > 0:
                raise InputError(f"{key}.mu = {self.mu} must be > 0 (it is the median of a lognormal prior).")
        if self.fixed is not None:
            self.fixed = float(self.fixed)
            if not self.lower <= self.fixed <= self.upper:
                raise InputError(f"{key}.fixed = {self.fixed} lies outside the bounds [{self.lower}, {self.upper}].")
        else:
            self._check_mass()

    # ------------------------------------------------------------------ prior in x
    def _std_bounds(self) -> tuple[float, float]:
        """Bounds standardised to the prior's underlying normal (normal / lognormal)."""
        if self.prior == "normal":
            return (self.lower - self.mu) / self.sigma, (self.upper - self.mu) / self.sigma
        lm = math.log(self.mu)
        return (math.log(self.lower) - lm) / self.sigma, (math.log(self.upper) - lm) / self.sigma

    def prior_mass(self) -> float:
        """Probability of the untruncated prior inside the bounds (1 for uniform/loguniform)."""
        if self.prior in ("uniform", "loguniform"):
            return 1.0
        a, b = self._std_bounds()
        return _phi(b) - _phi(a)

    def _check_mass(self) -> None:
        mass = self.prior_mass()
        if mass < MIN_PRIOR_MASS:
            if self.prior == "normal":
                m, s = self.mu, self.sigma
            else:  # moments of the lognormal in the parameter's own unit
                m = self.mu * math.exp(self.sigma**2 / 2)
                s = m * math.sqrt(math.expm1(self.sigma**2))
            raise InputError(
                f"{self.key}: bounds [{self.lower:g}, {self.upper:g}] exclude the prior's mass "
                f"(mean {m:g}, sd {s:g})."
            )

    def log_prior_x(self, x: float) -> float:
        """Normalised log density of the (truncated) prior at physical value ``x``."""
        if not self.lower <= x <= self.upper:
            return -math.inf
        if self.prior == "uniform":
            return -math.log(self.upper - self.lower)
        if self.prior == "loguniform":
            return -math.log(x) - math.log(math.log(self.upper / self.lower))
        mass = self.prior_mass()
        if self.prior == "normal":
            z = (x - self.mu) / self.sigma
            return -0.5 * z * z - math.log(self.sigma * math.sqrt(2 * math.pi) * mass)
        z = (math.log(x) - math.log(self.mu)) / self.sigma
        return -0.5 * z * z - math.log(x * self.sigma * math.sqrt(2 * math.pi) * mass)

    def sample_x(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` independent draws from the truncated prior, in the physical unit."""
        u = rng.random(n)
        if self.prior == "uniform":
            return self.lower + u * (self.upper - self.lower)
        if self.prior == "loguniform":
            return self.lower * (self.upper / self.lower) ** u
        a, b = self._std_bounds()
        z = stats.truncnorm.ppf(u, a, b)
        if self.prior == "normal":
            x = self.mu + self.sigma * z
        else:
            x = self.mu * np.exp(self.sigma * z)
        return np.clip(x, self.lower, self.upper)

    # ------------------------------------------------------------------ internal coordinate
    def to_internal(self, x: float | np.ndarray) -> float | np.ndarray:
        """Physical value -> internal coordinate (``ln x`` for log scale)."""
        return np.log(x) if self.scale == "log" else x

    def from_internal(self, y: float | np.ndarray) -> float | np.ndarray:
        """Internal coordinate -> physical value."""
        return np.exp(y) if self.scale == "log" else y

    @property
    def internal_bounds(self) -> tuple[float, float]:
        """Bounds in the internal coordinate."""
        return float(self.to_internal(self.lower)), float(self.to_internal(self.upper))

    def log_prior_internal(self, y: float) -> float:
        """Log prior density of the internal coordinate (Jacobian ``dx/dy = x`` for log scale)."""
        x = float(self.from_internal(y))
        lp = self.log_prior_x(x)
        if self.scale == "log" and math.isfinite(lp):
            lp += math.log(x)
        return lp

    def to_dict(self) -> dict[str, Any]:
        """The spec as a JSON-ready dict."""
        return {"unit": self.unit, "lower": self.lower, "upper": self.upper, "prior": self.prior,
                "mu": self.mu, "sigma": self.sigma, "fixed": self.fixed, "scale": self.scale}


class ParameterSet:
    """An ordered collection of :class:`Parameter`; the free ones form the vector ``theta``.

    Parameters
    ----------
    parameters : iterable of Parameter
        In the order the free vector should use. Names must be unique.
    """

    def __init__(self, parameters: Iterable[Parameter]):
        self.parameters: list[Parameter] = list(parameters)
        names = [p.name for p in self.parameters]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise InputError(f"fit.parameters: parameter '{sorted(dup)[0]}' is given twice.")
        self.free: list[Parameter] = [p for p in self.parameters if p.fixed is None]
        if not self.free:
            raise InputError("fit.parameters: every parameter is fixed; nothing to fit.")
        self._by_name = {p.name: p for p in self.parameters}
        lo, hi = zip(*(p.internal_bounds for p in self.free))
        self.lower = np.array(lo, float)
        self.upper = np.array(hi, float)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_config(cls, section: Mapping[str, Mapping[str, Any]], units: Mapping[str, str] | None = None,
                    key: str = "fit.parameters") -> "ParameterSet":
        """Build from a config section ``{name: {prior, lower, upper, mu, sigma, fixed, scale, unit}}``.

        Parameters
        ----------
        section : mapping
            The ``fit.parameters`` mapping of a config.
        units : mapping, optional
            Default units by parameter name (a ``unit`` key in an entry wins).
        key : str
            Key path of ``section`` for error messages.

        Raises
        ------
        InputError
            On an unknown key, missing bounds, bad values or bounds that exclude the prior mass.
        """
        if not isinstance(section, Mapping) or not section:
            raise InputError(f"{key}: must be a non-empty mapping of parameter names to specs.")
        allowed = set(PARAMETER_SCHEMA["properties"])
        params = []
        for name, spec in section.items():
            k = f"{key}.{name}"
            if not isinstance(spec, Mapping):
                raise InputError(f"{k}: must be a mapping with at least lower and upper.")
            extra = sorted(set(spec) - allowed)
            if extra:
                raise InputError(f"{k}: unknown key '{extra[0]}'; allowed keys are {', '.join(sorted(allowed))}.")
            for req in ("lower", "upper"):
                if req not in spec:
                    raise InputError(f"{k}: missing required key '{req}'.")
            unit = spec.get("unit", (units or {}).get(name, ""))
            params.append(Parameter(name=str(name), unit=unit, lower=spec["lower"], upper=spec["upper"],
                                    prior=spec.get("prior", "uniform"), mu=spec.get("mu"),
                                    sigma=spec.get("sigma"), fixed=spec.get("fixed"),
                                    scale=spec.get("scale", "linear"), key=k))
        return cls(params)

    # ------------------------------------------------------------------ mapping
    @property
    def ndim(self) -> int:
        """Number of free parameters."""
        return len(self.free)

    @property
    def names(self) -> list[str]:
        """Names of the free parameters, in vector order."""
        return [p.name for p in self.free]

    @property
    def all_names(self) -> list[str]:
        """Names of all parameters, fixed included."""
        return [p.name for p in self.parameters]

    def __getitem__(self, name: str) -> Parameter:
        return self._by_name[name]

    def __contains__(self, name: str) -> bool:
        return name in self._by_name

    def to_dict(self, theta: np.ndarray) -> dict[str, float]:
        """Free vector (internal coordinates) -> dict of physical values, fixed ones included."""
        theta = np.asarray(theta, float)
        out: dict[str, float] = {}
        it = iter(theta)
        for p in self.parameters:
            out[p.name] = p.fixed if p.fixed is not None else float(p.from_internal(next(it)))
        return out

    def from_dict(self, values: Mapping[str, float]) -> np.ndarray:
        """Dict of physical values -> free vector in internal coordinates."""
        try:
            return np.array([float(p.to_internal(float(values[p.name]))) for p in self.free])
        except KeyError as exc:
            raise InputError(f"fit.parameters: no value given for '{exc.args[0]}'.") from None

    def physical(self, samples: np.ndarray) -> np.ndarray:
        """Array (..., ndim) of internal coordinates -> physical values (free parameters only)."""
        samples = np.array(samples, float, copy=True)
        for i, p in enumerate(self.free):
            samples[..., i] = p.from_internal(samples[..., i])
        return samples

    def in_bounds(self, theta: np.ndarray) -> bool:
        """Is the free vector inside the (internal) box?"""
        theta = np.asarray(theta, float)
        return bool(np.all(theta >= self.lower) and np.all(theta <= self.upper))

    def log_prior(self, theta: np.ndarray) -> float:
        """Log prior density of the free vector in internal coordinates; ``-inf`` outside bounds."""
        theta = np.asarray(theta, float)
        if not np.all(np.isfinite(theta)) or not self.in_bounds(theta):
            return -math.inf
        return float(sum(p.log_prior_internal(y) for p, y in zip(self.free, theta)))

    def sample_prior(self, n: int, rng: np.random.Generator | int | None = None) -> np.ndarray:
        """``n`` draws from the prior as free vectors in internal coordinates, shape (n, ndim)."""
        rng = np.random.default_rng(rng)
        cols = [p.to_internal(p.sample_x(n, rng)) for p in self.free]
        return np.column_stack(cols)

    # unit cube used by NLopt: every free coordinate scaled to [0, 1] so that one step size and one
    # tolerance fit all parameters, whatever their units (REFERENCES.md 5: DIRECT rescales anyway).
    def to_unit(self, theta: np.ndarray) -> np.ndarray:
        """Internal coordinates -> unit cube."""
        return (np.asarray(theta, float) - self.lower) / (self.upper - self.lower)

    def from_unit(self, u: np.ndarray) -> np.ndarray:
        """Unit cube -> internal coordinates."""
        return self.lower + np.asarray(u, float) * (self.upper - self.lower)

    def spec(self) -> dict[str, dict[str, Any]]:
        """All parameter specs as a JSON-ready dict."""
        return {p.name: p.to_dict() for p in self.parameters}
