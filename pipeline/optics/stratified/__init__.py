"""Exact laser paths through the tank when the liquid's index depends on z only.

In a medium n(z) the horizontal components of the optical momentum p = n omega are invariants
(Snell's law in the continuous limit, DESIGN.md "Physics": n cos(elevation) = beta), and with the
ray parameter t of Sharma et al. (Appl. Opt. 21, 1982; dx/dt = p, ds = n dt) the vertical motion
obeys p_z^2 = n(z)^2 - beta^2 = g(z).  Between turning points (g = 0) z is monotone and

    t = int dz / sqrt(g),   s = int n dz / sqrt(g),   OPL = int n^2 dz / sqrt(g),

the horizontal distance being beta * t along a fixed horizontal direction.  So a ray is not
integrated step by step: it is a sequence of *legs* (z monotone between two levels), each a
quadrature, joined at turning points and at the planar faces of the tank, where Snell's law (the
tangential momentum is conserved exactly, component by component) and the Fresnel equations act.

Quadrature (why it is exact to rounding, ~1e-15 m over a metre of path)
-----------------------------------------------------------------------
* Each leg [z_lo, z_hi] is split at its midpoint into two halves, each integrated in the variable
  u with z = z_end -+ u^2 anchored at its own end.  Near a turning point g ~ |g'| u^2, so the
  integrand 2 u w / sqrt(g) is analytic in u: the 1/sqrt|z - z_t| singularity disappears (the
  classical substitution for Abel-type integrals).  The turning point itself is found by a
  safeguarded Newton iteration on the spline cubic (or in closed form for the analytic media).
* A STRATIFIED medium is a C2 cubic spline: its third derivative jumps at every knot, which would
  cap the order of any rule spanning a knot.  Panels are therefore the spline cells (mapped to u),
  on each of which the integrand is analytic and a few-point Gauss-Legendre rule converges
  geometrically.  The analytic media use uniform panels in u.
* An end that is not a turning point but nearly grazing (g small at a face) has a complex
  singularity close to the real axis; the first panel is then graded geometrically towards the
  anchor and the panels near it get more nodes (``nodes + 6``), the standard hp-remedy.
* g = n^2 - beta^2 is evaluated as g(anchor) + [g(z) - g(anchor)] with the bracket in divided-
  difference form, so that the tiny g near a turning point keeps its relative precision.
* Error estimate: every panel is also integrated with one node fewer; the sum of the absolute
  differences bounds the error of the leg (the rules converge geometrically, so the lower rule's
  error dominates the higher rule's).  ``StratifiedPath.error_estimate`` adds up the resulting
  position bounds |p|_max dt + ds over all legs traversed.

Legs are cached within a trace: beta is conserved bitwise across horizontal faces (only p_z is
recomputed there), so every arch of a bouncing beam repeats the same legs, computed once.  A
leg's half at the ray's start is built first, cell block by cell block, and a ray that ends
inside it (at ``max_length`` or a vertical face) stops the quadrature a block past its end:
such a cut leg is the ray's own and is never reused.  A trace
of the paper's bouncing beam through the whole tank plus 500 points sampled on it takes ~0.13 ms
(``bench_invariant``).

Scenes are the axis-aligned boxes of :mod:`pipeline.optics.scene`.  A box filled with a z-only graded
medium (STRATIFIED, LINEAR_N2, SECH) must not be overlapped by a box of higher priority (true of
the tank's liquid); homogeneous boxes hold straight segments.

Modules: :mod:`.layout` (constants, the packed row layouts), :mod:`.quadrature` (Gauss tables,
integrands, panel rules, half legs), :mod:`.legs` (build, evaluate and invert a leg),
:mod:`.turning` (turning points), :mod:`.kernel` (the Numba trace kernel and the kernels that
evaluate a path), :mod:`.path` (the Python API: ``trace_stratified``, ``StratifiedPath``,
``trace_stratified_many``, ``trace_alternative``), :mod:`.bench` (``bench_invariant``).
"""

from .bench import bench_invariant  # noqa: F401
from .kernel import _eval_kernel, _many_kernel, _region_of, _trace_kernel, _xy_at_z_kernel  # noqa: F401
from .layout import *  # noqa: F401,F403  (the public constants and the packed row layouts, layout.__all__)
from .layout import _MAXN  # noqa: F401
from .quadrature import _BLOCK, _GLW, _GLX, DEFAULT_MERGE_NODES, MERGE_RTOL, _nz  # noqa: F401
from .path import (StratifiedBatch, StratifiedPath, _check_options, _check_scene, _pack,  # noqa: F401
                   _packed, trace_alternative, trace_stratified, trace_stratified_many)
