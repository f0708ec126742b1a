"""Fresnel reflection and transmission at a planar interface between two dielectrics.

Reflectances from the amplitude coefficients (Born & Wolf, Principles of Optics, 1.5.2):
r_s = (n1 cos i - n2 cos t)/(n1 cos i + n2 cos t), r_p = (n2 cos i - n1 cos t)/(n2 cos i + n1 cos t),
t_s = 2 n1 cos i/(n1 cos i + n2 cos t), t_p = 2 n1 cos i/(n2 cos i + n1 cos t); the power
transmittances are T = (n2 cos t)/(n1 cos i) |t|^2, computed independently so that R + T = 1 is a
real check. Past the critical angle (n1 sin i > n2) the reflection is total.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def fresnel(n1: float, n2: float, cos_i: float):
    """Return (Rs, Rp, Ts, Tp, cos_t) for light from index n1 into n2 at incidence cosine cos_i.

    ``cos_t`` is -1 for total internal reflection (then Rs = Rp = 1, Ts = Tp = 0).
    """
    cos_i = min(abs(cos_i), 1.0)
    sin_t2 = (n1 / n2) ** 2 * (1.0 - cos_i * cos_i)
    if sin_t2 >= 1.0:
        return 1.0, 1.0, 0.0, 0.0, -1.0
    cos_t = math.sqrt(1.0 - sin_t2)
    a, b = n1 * cos_i, n2 * cos_t
    c, d = n2 * cos_i, n1 * cos_t
    rs = (a - b) / (a + b)
    rp = (c - d) / (c + d)
    ts = 2.0 * a / (a + b)
    tp = 2.0 * a / (c + d)
    k = b / a if a > 0.0 else 0.0
    return rs * rs, rp * rp, k * ts * ts, k * tp * tp, cos_t


@njit(cache=True)
def reflectance(n1: float, n2: float, cos_i: float, frac_s: float):
    """Power reflectance for a beam with fraction ``frac_s`` of its power s-polarised; and cos_t."""
    rs, rp, ts, tp, cos_t = fresnel(n1, n2, cos_i)
    return frac_s * rs + (1.0 - frac_s) * rp, cos_t


def brewster_angle(n1: float, n2: float) -> float:
    """Angle of incidence (rad) at which p-polarised light is not reflected."""
    return float(np.arctan2(n2, n1))


def critical_angle(n1: float, n2: float) -> float:
    """Angle of incidence (rad) beyond which light from n1 into n2 < n1 is totally reflected."""
    if n2 >= n1:
        raise ValueError("no critical angle when n2 >= n1")
    return float(np.arcsin(n2 / n1))
