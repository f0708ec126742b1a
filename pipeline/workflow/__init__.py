"""What runs around the stages: sweeps, reports, synthetic data, benches, ``rrte trace`` and ``rrte compile``."""
