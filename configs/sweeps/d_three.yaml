# Three-point sweep of the diffusion coefficient, fast settings (small camera, 16 laser sub-rays,
# MAP fit of D only). Run: snakemake --cores 2 --config sweeps='[d_three]'   (see configs/workflow.yaml)
name: d_three
description: medium.D at 3.0, 4.6 and 7.0 x 1e-10 m^2/s on the bouncing scene (laser 3.30 cm, one photo after one day); MAP fit of D and the extra centerline scatter, everything else known.
base: ../bouncing_330.yaml
set:
  camera.width: 640
  camera.height: 400
  camera.fx: 800.0
  render.sub_rays: 16
  extract:
    straight_line_min_length_px: 1.0e+5
    ghost_max_distance_px: 4.0
    mask_markers: false
    beam_sigma_px: 1.0
  fit:
    parameters:
      D: {prior: loguniform, lower: 1.0e-10, upper: 2.0e-9, scale: log, unit: m^2/s}
      s_extra_px: {prior: loguniform, lower: 0.01, upper: 2.0, scale: log, unit: px}
    likelihood: {correlation: ar1}
    optimizer: {n_starts: 1, maxeval: 300, seed: 0}
grid:
  medium.D: [3.0e-10, 4.6e-10, 7.0e-10]
stages: fit
image: photo
