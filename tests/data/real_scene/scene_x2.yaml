# Made by make_real_scene.py; do not edit by hand.
name: real_scene_x2
description: bouncing_330 in a cluttered lab photo (issue 16 test scene)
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
  sigma0: 0.002
  D: 4.6e-10
  time: 86400.0
laser:
  position:
  - -0.05
  - 0.05
  - 0.033
  direction:
  - 1.0
  - 0.0
  - 0.0
  wavelength: 5.32e-07
  power: 0.005
tracer:
  method: dp45
  rtol: 1.0e-10
  atol: 1.0e-12
camera:
  width: 1600
  height: 1000
  fx: 3000.0
  pose: rvec_tvec
  rvec:
  - 1.5349105146765085
  - 0.056282613543845894
  - -0.024982716983224407
  tvec:
  - -0.1695701806110922
  - 0.05771338125651873
  - 0.6078775530248351
render:
  sub_rays: 48
  background:
    type: checkerboard
    plane_y: 0.3
    origin:
    - -0.1
    - -0.05
    square: 0.02
    squares:
    - 30
    - 12
    white: 0.06
    black: 0.004
    wall: 0.02
    edge_softness: 0.3
markers:
  dictionary: DICT_4X4_50
  size: 0.012
  items:
  - id: 3
    center:
    - 0.075
    - -0.005
    - 0.071
  - id: 7
    center:
    - 0.29
    - -0.005
    - 0.071
photo:
  capture_time: '2024-03-02T09:00:00'
  seed: 5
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
      lower: 0.0002
      upper: 0.008
      unit: m
    h0:
      prior: normal
      mu: 0.03
      sigma: 0.002
      lower: 0.022
      upper: 0.04
      unit: m
    w_bottom:
      prior: normal
      mu: 0.6
      sigma: 0.01
      lower: 0.56
      upper: 0.64
      unit: ''
  times:
  - 86400.0
