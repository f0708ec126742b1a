# Made by make_split_scene.py; do not edit by hand.
name: split_scene
description: 'a sharp layer (sigma0 0.1 mm, 60 s) under a wide beam (waist 1.6 mm
  at 30.6 mm): the beam splits (issue 16)'
tank:
  inner_length: 0.4
  inner_width: 0.1
  inner_height: 0.15
  liquid_height: 0.08
  wall_thickness: 0.005
  bottom_thickness: 0.005
  glass_index: 1.5168
medium:
  model: series
  w_bottom: 0.6
  w_top: 0.0
  h0: 0.03
  sigma0: 0.0001
  D: 4.6e-10
  time: 60.0
laser:
  position:
  - -0.05
  - 0.05
  - 0.0306
  direction:
  - 1.0
  - 0.0
  - 0.0
  wavelength: 5.32e-07
  power: 0.005
  waist: 0.0016
tracer:
  method: dp45
  rtol: 1.0e-10
  atol: 1.0e-12
camera:
  width: 800
  height: 500
  fx: 1500.0
render:
  sub_rays: 8192
  photon_spacing: 0.0004
  max_memory_gb: 32.0
photo:
  capture_time: '2024-03-01T10:01:00'
  seed: 3
fit:
  parameters:
    D:
      prior: loguniform
      lower: 1.5e-10
      upper: 2.0e-09
      scale: log
      unit: m^2/s
    sigma0:
      prior: uniform
      lower: 5.0e-05
      upper: 0.001
      unit: m
    h0:
      prior: normal
      mu: 0.03
      sigma: 0.0005
      lower: 0.028
      upper: 0.032
      unit: m
  times:
  - 60.0
