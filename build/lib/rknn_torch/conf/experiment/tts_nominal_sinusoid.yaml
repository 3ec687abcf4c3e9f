# @package _global_
# Paper Fig. 11–12: plant three_tank, case nominal, reference sinusoid.
defaults:
  - override /plant: three_tank
  - override /case: nominal
  - override /reference: sinusoid

name: tts_nominal_sinusoid
