"""Sub-pixel laser-beam centerlines from photos and renders (``rrte extract``).

The method, in order:

1. *Colour*: a detection signal that is the laser colour's excess over the other channels (a grey
   or white line cancels) and a localisation signal that is the laser's own channel (or, with
   ``extract.localise: luma``, the image's luma scaled to it: in a JPEG the channel of a saturated
   colour is partly chroma, which JPEG subsamples and quantises coarsely).  ``extract.color``: green, red, blue,
   white, explicit ``channel_weights``, or a hue distance.
2. *Background*: median of block means over ``background_scale_px``, subtracted from the detection
   signal (the profile fit models what is left as a local linear background).
3. *Ridges* on a downscaled work image (at most ``work_max_pixels``): Hessian of the
   Gaussian-smoothed signal at the beam's scale, Steger's sub-pixel maximum test along the
   Hessian normal (C. Steger, "An unbiased detector of curvilinear structures", IEEE PAMI 20(2),
   1998), a noise-relative strength threshold and a line-not-blob eigenvalue test; skeleton;
   segments split at junctions.
4. *Distractors*: ArUco markers (cv2.aruco) and white-saturated spots are masked; segments that are
   straight within ``straight_line_tolerance_px`` over ``straight_line_min_length_px`` (alone or
   with collinear pieces: glass edges, the liquid surface), too wide for the beam (glow, spots),
   curling tighter than ``min_curvature_radius_px`` (a spot's rim), or fainter and parallel to a
   brighter one within ``ghost_max_distance_px`` (reflections) are rejected.  With a guide
   (``rrte extract --guide fit.json`` or ``--guide prior``) segments outside the tube around the
   forward model's predicted curve are rejected too; ``extract.keep`` / ``extract.drop`` polygons
   override the automatic choice.
5. *Path*: the longest segment is extended greedily at both ends by continuations or bounce
   corners (the ends' tangent lines meet ahead of both) within ``max_gap_px``, giving one ordered
   curve, oriented from ``entry_pixel`` / ``entry_side``.  With a guide the segments are chained
   in their order along the predicted curve instead, across occluders and the bottom glass.  The
   open ends and both ends of a jump through the bottom glass are continued along their tangents
   (the ridge stops short of a bounce tip, where the beam meets its mirror image in the bottom);
   where the beam really ends there is measured in step 6.
6. *Sub-pixel centre* at full resolution: per point, a Gaussian-plus-linear-background fit of the
   pixels in a small window across the curve (saturated pixels left out: a flank fit), two passes;
   standard error from the fit's sandwich covariance with a measured noise model (variance vs
   intensity and the residual autocorrelation, see the kernel docstrings).  With a guide, the
   centres its fan of sub-rays predicts the image cannot localise (the beam's streaks cross or
   crowd it: :mod:`.fan`, :meth:`.guide.Guide.unresolved`) are flagged, not measurements.

Performance: the ridge search runs on the work image; the full-resolution work is limited to the
pixels near the curve.

Modules, one a step: :mod:`.colour` (1), :mod:`.background` (2), :mod:`.ridges` (3),
:mod:`.distractors` (4), :mod:`.guide` (4c: the predicted beam of a fit or the prior, and the
user's ``extract.keep`` / ``extract.drop`` regions), :mod:`.path` (5), :mod:`.profile`, :mod:`.glow`, :mod:`.gaps` and
:mod:`.refine` (6);
:mod:`.extract` runs them in order, :mod:`.output` writes the CSV, sidecar and overlay and is the
``rrte extract`` command, :mod:`.settings` holds the config section, :mod:`.result` the returned
types, :mod:`.bench` is ``rrte bench extract``, :mod:`.offsets` measures the signed offset of a
centerline from a true curve (a bias of the centre, issue 17), :mod:`.image_centre` the beam
image's centre on a clean render's radiance (the truth of the render test scenes).
"""

from .settings import EXTRACT_DEFAULTS, extract_config  # noqa: F401
from .bench import (  # noqa: F401
    bench_extract,
    bench_render_case,
    compare_to_render_truth,
    real_scene_case,
    render_truth,
)
from .extract import extract  # noqa: F401
from .guide import Guide, guide_from_fit, guide_from_prior  # noqa: F401
from .output import (  # noqa: F401
    add_arguments,
    command,
    draw_overlay,
    extract_file,
    read_centerline_csv,
    write_centerline_csv,
    write_overlay,
)
from .path import predict_beam_geometry, predict_entry  # noqa: F401
from .result import (  # noqa: F401
    FLAG_BRIDGE,
    FLAG_FIT_FAILED,
    FLAG_INVALID,
    FLAG_MASKED,
    FLAG_NAMES,
    FLAG_NEAR_BRANCH,
    FLAG_OUTLIER,
    FLAG_OVERLAP,
    FLAG_PREDICTED,
    FLAG_SATURATED,
    FLAG_UNRESOLVED,
    Candidate,
    Centerline,
)
