"""The sampler's chain on disk: crash-safe checkpoints, one writer at a time, and whose chain it is.

emcee's ``HDFBackend`` writes every step into the HDF5 file in place; a SIGKILL during such a write
can leave the file's metadata torn so that it never opens again. :class:`Chain` keeps the chain in
memory (it is emcee's in-memory ``Backend``) and *checkpoints* it: a complete HDF5 copy in
emcee's layout (``emcee.backends.HDFBackend(path, read_only=True)`` reads it) is written beside the
chain, fsync'd and renamed over it (:func:`pipeline.atomic.atomic_path`), so at any instant the file
on disk is a whole chain, the old one or the new one. A checkpoint is taken after a step when the
time since the last one is at least ``1 / overhead`` times the last write's duration (by default 5 %
of the run is spent writing; a kill loses the steps since the last checkpoint, a few seconds of
work), and at the end of the run, also after an exception or Ctrl-C. The random state of the
ensemble is saved with every checkpoint, so a resumed run continues the very chain an uninterrupted
run would have made.

:func:`locked` holds an exclusive ``fcntl.flock`` on ``<chain>.lock`` for the whole run: a second
sampler on the same file is refused at once, naming the process that writes it.

:func:`provenance` records what a chain is a posterior *of*: the sha256 of the resolved config
(without ``fit.sampler``, whose stopping rules and worker counts do not change the posterior), of
each centerline CSV and of the fit JSON it started from, of the index table's rows (a table given
as a file changes without the config's text), the walker count and the parameter names.
An existing chain is continued only if its record matches (else exit 2, naming what differs).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import time
from pathlib import Path
from typing import Any, Iterator, Sequence

import emcee
import h5py
import numpy as np

from ..atomic import atomic_path
from ..config import content_sha256
from ..errors import InputError

#: group attribute holding the provenance record (JSON)
PROVENANCE_ATTR = "rrte_provenance"
RESTART_HINT = "rerun with --restart to start a new chain (the old one is replaced)"

_HELD: dict[str, int] = {}  # lock file -> depth, for locks this process holds


@contextlib.contextmanager
def locked(path: str | os.PathLike) -> Iterator[None]:
    """Hold an exclusive lock on the chain ``path`` (``<path>.lock``) for the block.

    Re-entrant within one process (``rrte sample`` takes it for the whole command, and
    :func:`pipeline.infer.sample.sample_posterior` again around sampling).

    Raises
    ------
    InputError
        At once, if another process holds the lock: ``"<path>: is being written by process N ..."``.
    """
    lock_path = Path(f"{path}.lock")
    key = str(lock_path.resolve())
    if key in _HELD:
        _HELD[key] += 1
        try:
            yield
        finally:
            _HELD[key] -= 1
        return
    try:
        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as exc:
        raise InputError(f"{lock_path}: cannot create the chain's lock file ({exc.strerror}).") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        pid = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
        os.close(fd)
        raise InputError(f"{path}: is being written by process {pid}; wait for it to finish (or stop it) "
                         "before starting another sampler on this chain.") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    _HELD[key] = 1
    try:
        yield
    finally:
        del _HELD[key]
        os.close(fd)  # releases the lock; the file stays (removing it would race a waiting process)


def provenance(config: dict, centerlines: Sequence[str | os.PathLike], fit_path: str | os.PathLike | None,
               nwalkers: int, names: Sequence[str], coordinates: Sequence[str] | None = None) -> dict[str, Any]:
    """The record of what a chain samples (see the module docstring).

    ``coordinates`` names what the chain's columns are when they are not ``names`` themselves
    (:mod:`pipeline.infer.identified`): the same parameters sampled in other coordinates make
    another chain.
    """
    from ..physics.index_table import from_medium
    from ..workflow.report import sha256_file

    medium = config.get("medium") if isinstance(config.get("medium"), dict) else {}
    return {"config_sha256": content_sha256(config, drop=("fit.sampler",)),
            # a table given as a file can change while the config's text does not
            "index_table_sha256": from_medium(medium).sha256,
            "centerlines_sha256": {str(p): sha256_file(p) for p in centerlines},
            "fit_sha256": None if fit_path is None else sha256_file(fit_path),
            "nwalkers": int(nwalkers), "parameters": list(names),
            "coordinates": list(coordinates if coordinates is not None else names)}


def provenance_difference(stored: dict | None, current: dict) -> str | None:
    """What differs between two provenance records, as a phrase; None if they agree."""
    if stored is None:
        return "it has no provenance record (written by an older rrte or another program)"
    if stored.get("parameters") != current["parameters"]:
        return f"it samples the parameters {stored.get('parameters')}, the config fits {current['parameters']}"
    if stored.get("coordinates", stored.get("parameters")) != current["coordinates"]:
        return f"its columns are {stored.get('coordinates', stored.get('parameters'))}, this run samples {current['coordinates']}"
    if stored.get("nwalkers") != current["nwalkers"]:
        return f"it has {stored.get('nwalkers')} walkers, this run asks for {current['nwalkers']}"
    if stored.get("config_sha256") != current["config_sha256"]:
        return "it was sampled with a different config (the resolved content's sha256 differs)"
    if "index_table_sha256" in stored and stored["index_table_sha256"] != current.get("index_table_sha256"):
        return "it was sampled with another index table (the sha256 of medium.index_table's rows differs)"
    old = dict(stored.get("centerlines_sha256") or {})
    new = current["centerlines_sha256"]
    if sorted(old.values()) != sorted(new.values()):
        extra = [p for p, h in new.items() if h not in old.values()]
        if extra:
            return f"the centerline {extra[0]} is not one of the {len(old)} it was sampled from"
        return f"it was sampled from {len(old)} centerlines, this run gives {len(new)}"
    if stored.get("fit_sha256") != current["fit_sha256"]:
        return "it started from a different fit JSON (sha256 differs)"
    return None


class Chain(emcee.backends.Backend):
    """An in-memory emcee backend checkpointed atomically to an HDF5 file (module docstring).

    Parameters
    ----------
    path : path
        The HDF5 file.
    name : str
        HDF5 group of the chain (emcee's default ``'mcmc'``).
    overhead : float
        Largest fraction of the run's time spent writing checkpoints (0 < overhead <= 1).
    """

    def __init__(self, path: str | os.PathLike, name: str = "mcmc", overhead: float = 0.05):
        super().__init__()
        if not 0 < overhead <= 1:
            raise ValueError(f"checkpoint overhead {overhead} must be in (0, 1]")
        self.path = Path(path)
        self.name = name
        self.overhead = float(overhead)
        self.provenance: dict | None = None
        self._stored_provenance: dict | None = None
        self.iteration = 0  # (emcee's reset() sets the rest when a new chain starts)
        self.saved = 0  # steps in the file on disk
        self._last_end = time.monotonic()
        self._last_cost = 0.0

    @classmethod
    def open(cls, path: str | os.PathLike, nwalkers: int, ndim: int, *, name: str = "mcmc",
             provenance: dict | None = None, restart: bool = False, overhead: float = 0.05) -> Chain:
        """The chain in ``path`` ready to continue, or an empty one (nothing on disk changes yet).

        Raises
        ------
        InputError
            If the file is not a chain, holds another shape, or its provenance differs from
            ``provenance`` (when given); the message says to use ``--restart``.
        """
        chain = cls(path, name=name, overhead=overhead)
        chain.provenance = provenance
        _remove_stale_parts(chain.path)
        if restart or not chain.path.exists():
            return chain
        chain._load()
        if chain.initialized and chain.iteration > 0:
            if chain.shape != (nwalkers, ndim):
                raise InputError(f"{path}: holds a chain of {chain.nwalkers} walkers x {chain.ndim} parameters, "
                                 f"not {nwalkers} x {ndim}; {RESTART_HINT}.")
            if provenance is not None:
                why = provenance_difference(chain._stored_provenance, provenance)
                if why is not None:
                    raise InputError(f"{path}: this chain cannot be continued: {why}; {RESTART_HINT}.")
        else:
            chain.initialized = False  # an empty chain: start afresh
        return chain

    def _load(self) -> None:
        try:
            with h5py.File(self.path, "r") as f:
                g = f[self.name]
                it = int(g.attrs["iteration"])
                nwalkers, ndim = int(g.attrs["nwalkers"]), int(g.attrs["ndim"])
                chain = np.asarray(g["chain"][:it], float)
                log_prob = np.asarray(g["log_prob"][:it], float)
                accepted = np.asarray(g["accepted"][:], float)
                state = [g.attrs[k] for k in sorted(g.attrs) if k.startswith("random_state_")]
                prov = g.attrs.get(PROVENANCE_ATTR)
        except (OSError, KeyError, ValueError, TypeError) as exc:
            why = str(exc).splitlines()[0] if str(exc) else exc.__class__.__name__
            raise InputError(f"{self.path}: is not a readable sampler chain ({why[:80]}); {RESTART_HINT}.") from None
        if chain.shape != (it, nwalkers, ndim) or log_prob.shape != (it, nwalkers) or (it > 0 and len(state) != 5):
            raise InputError(f"{self.path}: the chain's datasets are inconsistent; {RESTART_HINT}.")
        self.reset(nwalkers, ndim)
        self.chain, self.log_prob, self.accepted, self.iteration = chain, log_prob, accepted, it
        self.random_state = (str(state[0]), np.asarray(state[1], np.uint32), int(state[2]), int(state[3]),
                             float(state[4])) if it > 0 else None
        self._stored_provenance = json.loads(prov) if prov is not None else None
        self.saved = it

    def save_step(self, state, accepted) -> None:
        """emcee's in-memory step, then a checkpoint if one is due."""
        super().save_step(state, accepted)
        if time.monotonic() - self._last_end >= self._last_cost / self.overhead:
            self.checkpoint()

    def checkpoint(self) -> None:
        """Write the whole chain to a temporary file, fsync it and rename it over :attr:`path`."""
        if not self.initialized or self.iteration == self.saved:
            return
        t0 = time.monotonic()
        it = self.iteration
        with atomic_path(self.path) as tmp:
            with h5py.File(tmp, "w") as f:
                g = f.create_group(self.name)
                g.attrs.update({"version": emcee.__version__, "nwalkers": self.nwalkers, "ndim": self.ndim,
                                "has_blobs": False, "iteration": it})
                g.create_dataset("accepted", data=self.accepted)
                # resizable like HDFBackend's datasets, so emcee itself could continue the file
                g.create_dataset("chain", data=self.chain[:it], maxshape=(None, self.nwalkers, self.ndim))
                g.create_dataset("log_prob", data=self.log_prob[:it], maxshape=(None, self.nwalkers))
                for i, v in enumerate(self.random_state):
                    g.attrs[f"random_state_{i}"] = v
                if self.provenance is not None:
                    g.attrs[PROVENANCE_ATTR] = json.dumps(self.provenance, sort_keys=True)
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)  # the data reach the disk before the rename makes them the chain
            finally:
                os.close(fd)
        dfd = os.open(self.path.parent if str(self.path.parent) else ".", os.O_RDONLY)
        try:
            os.fsync(dfd)  # and the rename itself survives a power cut
        finally:
            os.close(dfd)
        self.saved = it
        self._last_end = time.monotonic()
        self._last_cost = self._last_end - t0


def _remove_stale_parts(path: Path) -> None:
    """Temporary checkpoint files of a killed run (only the lock holder calls this)."""
    parent = path.parent if str(path.parent) else Path(".")
    for part in parent.glob(f".{path.name}.*.part{path.suffix}"):
        with contextlib.suppress(OSError):
            part.unlink()
