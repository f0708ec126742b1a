# Made by make_bending_scene.py; do not edit by hand.
name: bending_scene
description: "Laser entering the top of the gradient 2\xB0 upward turns over and bends\
  \ down; it never reaches the bottom glass."
tank:
  inner_length: 0.4
  inner_width: 0.1
  inner_height: 0.15
  liquid_height: 0.08
medium:
  model: series
  w_bottom: 0.6
  h0: 0.03
  sigma0: 0.002
  D: 4.6e-10
  time: 86400.0
laser:
  position:
  - -0.05
  - 0.05
  - 0.048
  direction:
  - 1.0
  - 0.0
  - 0.035
camera:
  width: 800
  height: 500
  fx: 1500.0
render:
  sub_rays: 1024
  photon_spacing: 0.0004
