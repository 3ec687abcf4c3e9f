# @package _global_
# The quadruple-tank example (docs/add_a_plant.md): nominal case, staircase on both levels.
defaults:
  - override /plant: quadruple_tank
  - override /case: nominal
  - override /reference: staircase

name: quadruple_tank_staircase
