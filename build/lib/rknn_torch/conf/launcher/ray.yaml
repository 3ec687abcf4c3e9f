# @package _global_
# Ray (needs: pip install -e '.[ray]', in its own environment: it pins cloudpickle < 3):
#   python scripts/run.py -m launcher=ray controller.horizon=3,5,8
defaults:
  - override /hydra/launcher: ray

hydra:
  launcher:
    ray:
      init:
        num_cpus: 2
