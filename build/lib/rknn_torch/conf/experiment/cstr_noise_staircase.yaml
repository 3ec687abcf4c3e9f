# @package _global_
# do-mpc's CSTR example (Klatt & Engell): plant cstr, case noise, reference staircase.
defaults:
  - override /plant: cstr
  - override /case: noise
  - override /reference: staircase

name: cstr_noise_staircase
