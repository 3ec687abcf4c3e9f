# @package _global_
# Paper Fig. 21–22: plant van_de_vusse, case noise, reference staircase.
defaults:
  - override /plant: van_de_vusse
  - override /case: noise
  - override /reference: staircase

name: vdv_noise_staircase
