# The paper's "bouncing laser beams" scene, laser at 2.58 cm (Ament et al. 2014; seed slides).
# Tank size and sugar preparation are not published; these are the values of a typical demo
# (REFERENCES.md 3c): a 3 cm layer of 60 % sucrose under water, one day of diffusion.
name: bouncing_258
description: Bouncing laser beam, laser 2.58 cm above the inner bottom, 1.33 < n < 1.45.
tank:
  inner_length: 0.40
  inner_width: 0.10
  inner_height: 0.15
  liquid_height: 0.08
  wall_thickness: 0.005
  bottom_thickness: 0.005
  glass_index: 1.5168
medium:
  model: series
  w_bottom: 0.60
  w_top: 0.0
  h0: 0.03
  sigma0: 0.002
  D: 4.6e-10
  time: 86400.0
laser:
  position: [-0.05, 0.05, 0.0258]
  direction: [1.0, 0.0, 0.0]
  wavelength: 5.32e-7
  power: 0.005
tracer:
  method: dp45
  rtol: 1.0e-10
  atol: 1.0e-12
