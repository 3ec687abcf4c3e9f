# @package _global_
# Paper Fig. 17–18: plant van_de_vusse, case nominal, reference staircase.
defaults:
  - override /plant: van_de_vusse
  - override /case: nominal
  - override /reference: staircase

name: vdv_nominal_staircase
