# @package _global_
# Paper Fig. 15–16: plant three_tank, case uncertain, reference uncertain.
defaults:
  - override /plant: three_tank
  - override /case: uncertain
  - override /reference: uncertain

name: tts_uncertain
