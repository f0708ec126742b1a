"""How much of a parameter's posterior uncertainty comes from the camera.

With the camera's errors fitted as nuisance parameters (``camera_*``, :mod:`pipeline.infer.forward`),
the posterior variance of D splits into the part that moves with the camera parameters and the
rest. Regressing D's draws linearly on the camera parameters' draws, the explained fraction R^2 is
the share of the variance that fixing the camera at its (uncertain) estimate would remove;
``1 - sqrt(1 - R^2)`` is the share of the interval's width.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np


def camera_share(samples: np.ndarray, names: Sequence[str], target: str = "D") -> dict | None:
    """Share of ``target``'s posterior variance and interval width that comes from the camera.

    Parameters
    ----------
    samples : ndarray (n, ndim)
        Posterior draws, columns in the order of ``names``.
    names : sequence of str
        Parameter names; the camera's are those starting ``camera_``.
    target : str
        The parameter whose uncertainty is split.

    Returns
    -------
    dict or None
        ``variance_share`` (R^2 of the linear regression of the target on the camera parameters)
        and ``width_share`` (``1 - sqrt(1 - R^2)``); None without camera parameters, the target,
        or more draws than parameters.
    """
    names = list(names)
    cam = [i for i, n in enumerate(names) if n.startswith("camera_")]
    if target not in names or not cam:
        return None
    x = np.asarray(samples, float)
    if len(x) <= len(cam) + 1:
        return None
    y = x[:, names.index(target)]
    A = np.column_stack([np.ones(len(x)), x[:, cam]])
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    var = float(np.var(y))
    r2 = 0.0 if var == 0 else float(np.clip(1.0 - np.var(y - A @ coef) / var, 0.0, 1.0))
    return {"variance_share": r2, "width_share": 1.0 - float(np.sqrt(1.0 - r2)), "parameters": [names[i] for i in cam]}
