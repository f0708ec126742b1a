"""Progress of a running emcee chain as log lines, for runs without a progress bar.

A workflow job writes its output to a log file, where a tqdm bar is useless; ``rrte sample
--no-progress`` logs instead, about every ``every_s`` seconds, one line: the step (of the cap),
the running estimate of the largest autocorrelation time tau and the chain's length in units of
it, the mean acceptance fraction, and the sampling rate.
"""

from __future__ import annotations

import sys
import time
from typing import Any, TextIO

import numpy as np


#: steps in the chain's second half below which no tau is estimated (the estimate would be noise)
MIN_STEPS_FOR_TAU = 10


class ProgressLog:
    """Call :meth:`update` after every step of an ``emcee.EnsembleSampler``.

    Parameters
    ----------
    max_steps : int
        The chain's cap (total steps, earlier runs included).
    every_s : float
        Seconds between lines.
    stream : file, optional
        Where the lines go (default: ``sys.stderr``, which the workflow sends to the job's log).
    """

    def __init__(self, max_steps: int, every_s: float = 10.0, stream: TextIO | None = None):
        self.max_steps = int(max_steps)
        self.every_s = float(every_s)
        self.stream = stream
        self._t0 = self._last = time.monotonic()
        self._step0: int | None = None
        self.lines = 0

    def update(self, sampler: Any, force: bool = False) -> None:
        """Log a line if ``every_s`` has passed since the last (or if ``force``)."""
        now = time.monotonic()
        it = int(sampler.iteration)
        if self._step0 is None:
            self._step0 = it - 1
        if not force and now - self._last < self.every_s:
            return
        self._last = now
        # emcee's running estimate (tol=0: no error for a short chain), over the second half so that
        # the collapse of the starting ball does not inflate it
        tau = float("nan")
        if it - it // 2 >= MIN_STEPS_FOR_TAU:
            with np.errstate(invalid="ignore", divide="ignore"):
                tau = float(np.max(sampler.get_autocorr_time(discard=it // 2, tol=0, quiet=True)))
        acc = float(np.mean(sampler.acceptance_fraction))
        rate = (it - self._step0) / max(now - self._t0, 1e-9)
        length = f"{(it - it // 2) / tau:.1f} tau in the 2nd half" if np.isfinite(tau) and tau > 0 else "tau not yet estimable"
        print(f"rrte sample: step {it}/{self.max_steps}, tau_max ~ {tau:.3g} steps ({length}), "
              f"acceptance {acc:.3f}, {rate:.2g} steps/s", file=self.stream or sys.stderr, flush=True)
        self.lines += 1
