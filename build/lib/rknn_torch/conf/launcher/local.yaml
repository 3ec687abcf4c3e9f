# @package _global_
# Local parallel jobs: python scripts/run.py -m launcher=local controller.horizon=3,5,8
defaults:
  - override /hydra/launcher: joblib

hydra:
  launcher:
    n_jobs: 2
