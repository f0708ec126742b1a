"""Synthetic test images with known truth: re-exported from :mod:`pipeline.workflow.synthetic_beam`.

The image synthesis lives in the package so that ``rrte bench extract`` measures on the same
images as the tests without importing from ``tests``.
"""

from pipeline.workflow.synthetic_beam import *  # noqa: F401,F403
from pipeline.workflow.synthetic_beam import (  # noqa: F401
                                     BeamScene,
                                     charuco_views,
                                     compare_to_truth,
                                     distance_to_polyline,
                                     marker_corners_world,
                                     marker_plane_scene,
                                     photo_jpeg,
                                     photo_scene,
                                     render_clean,
                                     render_photo_linear,
                                     sensor,
)
