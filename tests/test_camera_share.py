"""The camera's share of a posterior interval, on draws with a known split."""

import numpy as np

from pipeline.infer.camera_share import camera_share


def test_camera_share_is_the_variance_explained_by_the_camera_parameters():
    rng = np.random.default_rng(0)
    n = 20000
    cam = rng.normal(size=(n, 2))
    other = rng.normal(size=n)
    D = 5.0 + 0.6 * cam[:, 0] + 0.8 * cam[:, 1] + 1.0 * other  # camera variance 1 of 2
    s = camera_share(np.column_stack([D, cam, other]), ["D", "camera_fx", "camera_pose_0", "sigma0"])
    assert abs(s["variance_share"] - 0.5) < 0.02
    assert abs(s["width_share"] - (1 - np.sqrt(0.5))) < 0.02
    assert s["parameters"] == ["camera_fx", "camera_pose_0"]
    assert camera_share(np.column_stack([D, other]), ["D", "sigma0"]) is None
