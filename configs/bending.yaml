# The paper's "bending a laser beam" scene: a beam sent slightly upward into the gradient bends
# back down without reaching the bottom glass (Ament et al. 2014; seed slides).
name: bending
description: Laser entering the gradient at a small upward angle bends downward.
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
  position: [-0.05, 0.05, 0.030]
  direction: [1.0, 0.0, 0.05]
