"""``rrte simulate``: laser photons, the camera-ray radiance estimate, ground truth and photo-like output."""
