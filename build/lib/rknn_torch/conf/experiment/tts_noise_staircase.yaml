# @package _global_
# Paper Fig. 13–14: plant three_tank, case noise, reference staircase.
defaults:
  - override /plant: three_tank
  - override /case: noise
  - override /reference: staircase

name: tts_noise_staircase
