"""``rrte calibrate`` and ``rrte extract``: the camera from ChArUco views, markers, the beam centerline."""
