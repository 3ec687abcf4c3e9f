# @package _global_
# Paper Fig. 23–24: plant van_de_vusse, case uncertain, reference uncertain.
defaults:
  - override /plant: van_de_vusse
  - override /case: uncertain
  - override /reference: uncertain

name: vdv_uncertain
