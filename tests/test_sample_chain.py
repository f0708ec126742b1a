"""The sampler's chain file (pipeline.infer.chain): survives SIGKILL, one writer, provenance checked."""

from __future__ import annotations

import json
import multiprocessing
import os
import time

import emcee
import h5py
import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.infer.chain import Chain, locked, provenance
from pipeline.infer.priors import Parameter, ParameterSet
from pipeline.infer.sample import sample_posterior

MEAN = np.array([1.0, -2.0])
PREC = np.linalg.inv(np.array([[1.0, 0.8], [0.8, 1.0]]))
PARAMS = ParameterSet([Parameter(f"x{i}", "", -20.0, 20.0) for i in range(2)])


class SlowGauss:
    """A correlated Gaussian that costs ``delay`` seconds an evaluation (so a step lasts a few ms
    and a kill can land anywhere in a step or a checkpoint); its values are deterministic."""

    def __init__(self, delay: float = 2e-4):
        self.delay = delay

    def __call__(self, x):
        time.sleep(self.delay)
        d = np.asarray(x) - MEAN
        return -0.5 * d @ PREC @ d


# a capped run: the stopping rule never fires, so the final length is exactly max_steps
RUN = dict(nwalkers=8, max_steps=600, check_every=100, target_tau=1e9, progress=False, seed=3)


def _run(path, overhead):
    sample_posterior(SlowGauss(), PARAMS, MEAN, backend_path=path, checkpoint_overhead=overhead, **RUN)


def test_chain_survives_50_kills_at_random_instants(tmp_path):
    ref = tmp_path / "ref.h5"
    t = time.perf_counter()
    _run(ref, 0.05)
    t_full = time.perf_counter() - t
    want = emcee.backends.HDFBackend(str(ref), read_only=True).get_chain()
    assert want.shape == (600, 8, 2)

    path = tmp_path / "killed.h5"
    rng = np.random.default_rng(0)
    ctx = multiprocessing.get_context("fork")
    # checkpoints take about half the time (overhead 1): many kills land inside a write or rename
    lengths, torn_writes = [], 0
    for _ in range(50):
        p = ctx.Process(target=_run, args=(path, 1.0))
        p.start()
        time.sleep(rng.uniform(0.0, t_full / 12))
        p.kill()  # SIGKILL: no cleanup of any kind
        p.join()
        torn_writes += any(f.name.startswith(".killed.h5.") for f in tmp_path.iterdir())
        if path.exists():
            # every kill leaves a chain that opens and can be continued
            c = Chain.open(path, 8, 2)
            lengths.append(c.iteration)
            assert c.iteration == 0 or np.array_equal(c.chain, want[:c.iteration])
    assert lengths == sorted(lengths), "a kill lost steps that an earlier checkpoint had saved"
    assert torn_writes > 0, "no kill hit a checkpoint being written; the test did not test that case"
    assert 0 < lengths[-1] < 600, lengths  # the kills interrupted the run, not a finished chain
    post = sample_posterior(SlowGauss(0.0), PARAMS, MEAN, backend_path=path, **RUN)
    assert post.summary["resumed"] and post.summary["n_steps"] == 600
    got = emcee.backends.HDFBackend(str(path), read_only=True).get_chain()
    # the chain continued through 50 kills is the chain of the uninterrupted run, step for step
    np.testing.assert_array_equal(got, want)
    assert not any(f.name.startswith(".killed.h5.") for f in tmp_path.iterdir())  # stale parts removed


def _hold(path, ready, stop):
    with locked(path):
        ready.set()
        stop.wait(30)


def test_second_sampler_is_refused_naming_the_writer(tmp_path):
    path = tmp_path / "c.h5"
    ctx = multiprocessing.get_context("fork")
    ready, stop = ctx.Event(), ctx.Event()
    p = ctx.Process(target=_hold, args=(path, ready, stop))
    p.start()
    try:
        assert ready.wait(30)
        with pytest.raises(InputError, match=rf"c.h5: is being written by process {p.pid}"):
            sample_posterior(SlowGauss(0.0), PARAMS, MEAN, backend_path=path, **RUN)
        assert not path.exists()
    finally:
        stop.set()
        p.join()
    # once the writer is gone the chain is free again
    sample_posterior(SlowGauss(0.0), PARAMS, MEAN, backend_path=path, **dict(RUN, max_steps=5))


def _prov(tmp_path, config, csv_text="a"):
    csv = tmp_path / "c.csv"
    csv.write_text(csv_text)
    return provenance(config, [csv], None, 8, PARAMS.names)


def test_chain_of_another_experiment_is_refused(tmp_path):
    path = tmp_path / "c.h5"
    kw = dict(RUN, max_steps=20)
    cfg = {"name": "a", "medium": {"D": 4.6e-10}, "fit": {"sampler": {"max_steps": 10}}}
    a = _prov(tmp_path, cfg)
    sample_posterior(SlowGauss(0.0), PARAMS, MEAN, backend_path=path, provenance=a, **kw)
    with h5py.File(path) as f:
        assert json.loads(f["mcmc"].attrs["rrte_provenance"]) == a
    # the sampler's stopping rules are not part of the posterior: a longer run continues the chain
    longer = _prov(tmp_path, {**cfg, "fit": {"sampler": {"max_steps": 99}}})
    post = sample_posterior(SlowGauss(0.0), PARAMS, MEAN, backend_path=path, provenance=longer,
                            **dict(kw, max_steps=30))
    assert post.summary["resumed"] and post.summary["n_steps"] == 30
    other_cfg = _prov(tmp_path, {**cfg, "medium": {"D": 5e-10}})
    with pytest.raises(InputError, match=r"c.h5: this chain cannot be continued: .*different config.*--restart"):
        sample_posterior(SlowGauss(0.0), PARAMS, MEAN, backend_path=path, provenance=other_cfg, **kw)
    other_csv = _prov(tmp_path, cfg, "b")
    with pytest.raises(InputError, match=r"the centerline .*c.csv is not one of the 1 it was sampled from"):
        sample_posterior(SlowGauss(0.0), PARAMS, MEAN, backend_path=path, provenance=other_csv, **kw)
    # --restart: a new chain, with the new record
    post = sample_posterior(SlowGauss(0.0), PARAMS, MEAN, backend_path=path, provenance=other_csv, restart=True,
                            **kw)
    assert not post.summary["resumed"] and post.summary["n_steps"] == 20
    with h5py.File(path) as f:
        assert json.loads(f["mcmc"].attrs["rrte_provenance"]) == other_csv


def test_chain_without_provenance_or_not_a_chain_is_refused(tmp_path):
    old = tmp_path / "old.h5"
    be = emcee.backends.HDFBackend(str(old))  # what earlier versions wrote, in place
    emcee.EnsembleSampler(8, 2, SlowGauss(0.0), backend=be).run_mcmc(MEAN + np.random.default_rng(0).normal(size=(8, 2)), 5)
    with pytest.raises(InputError, match="old.h5: .*no provenance record.*--restart"):
        Chain.open(old, 8, 2, provenance=_prov(tmp_path, {}))
    assert Chain.open(old, 8, 2).iteration == 5  # readable: emcee's layout
    text = tmp_path / "notes.h5"
    text.write_text("not a chain\n")
    with pytest.raises(InputError, match=r"notes.h5: is not a readable sampler chain .*--restart"):
        Chain.open(text, 8, 2)
    assert Chain.open(text, 8, 2, restart=True).iteration == 0
    assert text.read_text() == "not a chain\n"  # untouched until the new chain's first checkpoint
