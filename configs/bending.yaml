# The paper's "bending a laser beam" scene (Ament et al. 2014; seed slides): the laser enters
# above the sugar layer, tilted 2° upward, into the top of the gradient; the gradient turns it
# over (highest at x ~ 12 cm, 1.5 mm above its entry height) and bends it down, and it leaves
# through the far wall 3.9 cm above the bottom, 8° downward, without reaching the bottom glass
# (tests/test_scenes.py traces it and checks).
name: bending
description: Laser entering the top of the gradient 2° upward turns over and bends down; it never reaches the bottom glass.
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
laser:
  position: [-0.05, 0.05, 0.048]
  direction: [1.0, 0.0, 0.035]
