# @package _global_
# do-mpc's CSTR example (Klatt & Engell): plant cstr, case uncertain (β(t) estimated), constant reference.
defaults:
  - override /plant: cstr
  - override /case: uncertain
  - override /reference: uncertain

name: cstr_uncertain
