"""``rrte export``: the emcee posterior as an ArviZ ``InferenceData`` NetCDF file.

The chain of ``rrte sample`` (an ``emcee.backends.HDFBackend``, in the sampler's internal
coordinates: ln x for log-scaled parameters) becomes the ``posterior`` group in physical units,
one variable per free parameter with its unit as the ``units`` attribute, walkers as ArviZ
``chain`` and steps after the burn-in as ``draw``; ``sample_stats`` holds the log posterior
(``lp``) and whether each step was accepted. Burn-in and the sampler's diagnostics come from the
summary JSON when it is given (the same rule as ``rrte report``), so ``az.summary`` describes the
samples the summary did, before thinning. ArviZ is an optional dependency (``pip install
'rrte[analysis]'``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..atomic import atomic_path, check_writable
from ..errors import InputError


def _arviz():
    try:
        import arviz
    except ImportError:
        raise InputError("rrte export needs ArviZ: pip install 'rrte[analysis]' (or pip install arviz).") from None
    return arviz


def inference_data(chain: np.ndarray, log_prob: np.ndarray, names: list[str], units: Mapping[str, str],
                   *, burn: int = 0, attrs: Mapping[str, Any] | None = None):
    """An ArviZ ``InferenceData`` of an emcee chain in physical units.

    Parameters
    ----------
    chain : ndarray (steps, walkers, ndim)
        Samples in physical units.
    log_prob : ndarray (steps, walkers)
        Log posterior of each sample.
    names : list of str
        Parameter names, in the order of the chain's last axis.
    units : mapping
        Unit of each parameter (``units`` attribute of its variable; "" for none).
    burn : int
        Leading steps to leave out (the sampler's burn-in).
    attrs : mapping, optional
        Attributes of the posterior group (JSON-encoded when not a number or a string).
    """
    az = _arviz()
    chain = np.asarray(chain, float)[burn:]
    lp = np.asarray(log_prob, float)[burn:]
    # ArviZ's layout: (chain, draw) = (walker, step)
    post = {n: chain[:, :, i].T for i, n in enumerate(names)}
    accepted = np.vstack([np.ones((1, lp.shape[1]), bool), np.diff(chain, axis=0).any(axis=2)]) if len(lp) else \
        np.zeros_like(lp, bool)
    group_attrs = {k: (v if isinstance(v, (int, float, str)) else json.dumps(v)) for k, v in (attrs or {}).items()}
    idata = az.from_dict(posterior=post, sample_stats={"lp": lp.T, "accepted": accepted.T})
    idata.posterior.attrs.update(group_attrs)
    for n in names:
        idata.posterior[n].attrs["units"] = str(units.get(n, ""))
    return idata


def export_posterior(posterior_h5: str | Path, config: str | Path, output: str | Path,
                     summary: str | Path | None = None) -> Any:
    """Read ``rrte sample``'s backend (and summary), write the NetCDF file atomically; returns the
    ``InferenceData``."""
    from ..workflow.report import load_posterior
    from .fit import load_inference_config
    from .priors import ParameterSet

    _arviz()
    check_writable(output)
    _, fs = load_inference_config(config)
    params = ParameterSet.from_config(fs["parameters"])
    post = load_posterior(posterior_h5, params, summary)
    import emcee

    backend = emcee.backends.HDFBackend(str(posterior_h5), name="mcmc", read_only=True)
    sm = post.summary or {}
    attrs = {"source": str(posterior_h5), "burn_in": int(post.burn), "thin_of_summary": int(post.thin),
             "converged": int(bool(post.converged)), "reason": post.status_text,
             "tau": {n: float(t) for n, t in zip(params.names, post.tau)},
             "sampler": "emcee " + emcee.__version__}
    if "acceptance_fraction" in sm:
        attrs["acceptance_fraction"] = float(sm["acceptance_fraction"])
    idata = inference_data(post.chain, backend.get_log_prob(), params.names,
                           {p.name: p.unit for p in params.free}, burn=post.burn, attrs=attrs)
    with atomic_path(output) as tmp:
        idata.to_netcdf(str(tmp))
    return idata


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``rrte export``."""
    parser.add_argument("posterior", help="emcee HDF5 backend written by rrte sample")
    parser.add_argument("-c", "--config", required=True, help="the config rrte sample used (its fit section names the parameters)")
    parser.add_argument("--summary", default=None, help="rrte sample's summary JSON (burn-in, diagnostics; default: POSTERIOR with .json if it exists)")
    parser.add_argument("-o", "--output", required=True, help="ArviZ InferenceData NetCDF file to write (.nc)")


def command(args: argparse.Namespace) -> int:
    """Run ``rrte export``."""
    summary = args.summary
    if summary is None and Path(args.posterior).with_suffix(".json").is_file():
        summary = str(Path(args.posterior).with_suffix(".json"))
    idata = export_posterior(args.posterior, args.config, args.output, summary)
    p = idata.posterior
    print(f"rrte export: {args.output}: {p.sizes['chain']} walkers x {p.sizes['draw']} draws of "
          f"{', '.join(p.data_vars)} (burn-in {idata.posterior.attrs['burn_in']} left out)")
    return 0
