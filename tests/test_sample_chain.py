"""The sampler's chain file (pipeline.infer.chain): survives SIGKILL, one writer, provenance checked."""

from __future__ import annotations

import json
import multiprocessing

import emcee
import h5py
import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.infer.chain import Chain, locked, provenance
from pipeline.infer.priors import Parameter, ParameterSet
from pipeline.infer.sample import sample_posterior
from pipeline.workflow.reliability import KILL_RUN, SlowGauss, kill_chain

MEAN = SlowGauss.MEAN
PARAMS = ParameterSet([Parameter(f"x{i}", "", -20.0, 20.0) for i in range(2)])
RUN = KILL_RUN


def test_chain_survives_50_kills_at_random_instants(tmp_path):
    r = kill_chain(tmp_path, kills=50)
    assert r["chains_lost"] == 0, r  # every kill left a chain that opens, with every saved step
    assert r["lengths"] == sorted(r["lengths"]), r
    assert r["torn_writes"] > 0, "no kill hit a checkpoint being written; the test did not test that case"
    assert 0 < r["lengths"][-1] < 600, r  # the kills interrupted the run, not a finished chain
    # finished after 50 kills: exactly max_steps, and step for step the uninterrupted run's chain
    assert r["resumed"] and r["final_steps"] == 600 and r["identical"], r
    assert r["stale_parts_left"] == 0  # the killed runs' temporary files were removed on resume
    assert emcee.backends.HDFBackend(str(tmp_path / "killed.h5"), read_only=True).get_chain().shape == (600, 8, 2)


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
