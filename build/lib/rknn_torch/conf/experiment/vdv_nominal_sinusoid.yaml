# @package _global_
# Paper Fig. 19–20: plant van_de_vusse, case nominal, reference sinusoid.
defaults:
  - override /plant: van_de_vusse
  - override /case: nominal
  - override /reference: sinusoid

name: vdv_nominal_sinusoid
