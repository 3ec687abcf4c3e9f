# @package _global_
# Paper Fig. 8–10: plant three_tank, case nominal, reference staircase.
defaults:
  - override /plant: three_tank
  - override /case: nominal
  - override /reference: staircase

name: tts_nominal_staircase
