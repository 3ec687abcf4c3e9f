# @package _global_
# do-mpc's CSTR example (Klatt & Engell): plant cstr, case nominal, reference staircase.
defaults:
  - override /plant: cstr
  - override /case: nominal
  - override /reference: staircase

name: cstr_nominal_staircase
