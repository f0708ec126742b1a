# The view through the graded tank with no laser: a checkerboard behind the tank, bent by the
# index gradient as in background-oriented schlieren (BOS).
name: checkerboard
description: Checkerboard 0.2 m behind the tank seen through the stratified liquid; laser off.
tank:
  inner_length: 0.40
  inner_width: 0.10
  inner_height: 0.15
  liquid_height: 0.08
medium:
  model: series
  w_bottom: 0.60
  h0: 0.03
  sigma0: 0.002
  D: 4.6e-10
  time: 86400.0
  sigma_s: 0.0
laser:
  position: [-0.05, 0.05, 0.033]
  direction: [1.0, 0.0, 0.0]
render:
  laser: false
  supersample: 3
  background:
    type: checkerboard
    plane_y: 0.3
    origin: [0.0, -0.02]
    square: 0.01
    squares: [40, 12]
    white: 0.05
    black: 0.003
