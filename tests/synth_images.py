"""Synthetic test images with known truth: re-exported from :mod:`pipeline.synthetic_beam`.

The image synthesis lives in the package so that ``rrte bench extract`` measures on the same
images as the tests without importing from ``tests``.
"""

from pipeline.synthetic_beam import *  # noqa: F401,F403
from pipeline.synthetic_beam import (BeamScene, charuco_views, compare_to_truth,  # noqa: F401
                                     distance_to_polyline, marker_corners_world, marker_plane_scene,
                                     photo_jpeg, photo_scene, render_clean, render_photo_linear, sensor)
