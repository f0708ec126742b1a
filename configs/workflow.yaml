# What `snakemake --cores 2` runs (validated against configs/workflow.schema.json at start-up).
results: results

# The paper's scenes (configs/<name>.yaml): laser path (rrte trace), render + preview PNG (rrte simulate).
scenes:
  - bouncing_330
  - bouncing_258
  - bending

# Photo series: <dir>/experiment.yaml (scene as measured + fit section), the photos in the order
# of fit.times, and the truth where known. Each: extract every photo -> fit -> sample -> report.
# lab_series: the camera is unknown to the fit (calibrated from ChArUco views, posed by markers,
# its uncertainty in the posterior; docs/data.md). data_synthetic/bouncing_series (the exact
# camera, a self-consistency check) runs with
#   snakemake --cores 2 --config 'experiments=[{"name": "bouncing_series", "dir": "data_synthetic/bouncing_series", "photos": ["photo_0.jpg", "photo_1.jpg", "photo_2.jpg"], "truth": "truth.json"}]'
experiments:
  - name: lab_series
    dir: data_synthetic/lab_series
    photos: [photo_0.jpg, photo_1.jpg, photo_2.jpg]
    truth: truth.json

# Sampling of the default run. The chain is capped at max_steps (the posterior summary says when
# the cap, not convergence, stopped it); null uses the experiment's fit.sampler.max_steps.
sample:
  max_steps: null
  threads: 2

# The extract <-> fit iteration: after the first fit, extract every photo again with the fit's MAP
# curve as guide (rrte extract --guide fit.json: segments off the predicted beam are rejected) and
# fit the guided centerlines (a copy of the first fit where they equal the unguided ones);
# sample and report use them. false: sample the image-only centerlines (docs/extraction.md).
guided: true

# HTML beam-fit report per experiment (rrte report). false: stop after sampling.
report: true
report_options: "--quiet"

# `snakemake --cores 2 synthetic` regenerates these series of pipeline/workflow/synthetic.py in
# <synthetic_dir>/<series>/ (photos, ChArUco views, rrte calibrate's camera file, configs, truth).
synthetic_dir: data_synthetic
synthetic: [lab_series, bouncing_series]

# Parameter sweeps to run: names of configs/sweeps/<name>.yaml (e.g. `--config sweeps='[d_three]'`).
sweeps: []
