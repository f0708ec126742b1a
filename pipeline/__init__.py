"""rrte: reproduce laser-through-sugar-water experiments with the refractive radiative transfer equation.

Subpackages by stage: ``physics`` (what the liquid is: n(w), w(z, t), n(x), Fresnel), ``optics``
(the scene, the ray tracer, the exact stratified solver, the camera), ``render`` (``rrte
simulate``), ``measure`` (``rrte calibrate``, ``rrte extract``), ``infer`` (``rrte fit``, ``rrte
sample``) and ``workflow`` (sweeps, reports, synthetic data, benches); ``cli`` is the entry point.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

__version__ = "0.1.0"


def numba_cache_dir() -> str:
    """The folder of rrte's Numba cache: one per version of the package's source.

    Numba's on-disk cache checks only the file that defines a kernel, but rrte's kernels inline
    functions of other modules (the stratified solver's steps, the camera stage's lens model), so
    after an edit or an upgrade a kernel could be loaded stale, silently. Keyed by a hash of every
    source file that uses Numba (a kernel can only call, inline or freeze the globals of those),
    the cache is never stale, and an edit elsewhere (a report, the CLI) compiles nothing;
    ``$XDG_CACHE_HOME`` (default ``~/.cache``) holds it.
    """
    pkg = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for p in sorted(pkg.rglob("*.py")):
        data = p.read_bytes()
        if b"numba" in data:
            h.update(p.relative_to(pkg).as_posix().encode())
            h.update(data)
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return str(base / "rrte" / "numba" / h.hexdigest()[:16])


# before Numba is imported by any stage; a user's own NUMBA_CACHE_DIR wins
os.environ.setdefault("NUMBA_CACHE_DIR", numba_cache_dir())
