# @package _global_
# SLURM cluster (needs: pip install -e '.[slurm]'):
#   python scripts/run.py -m launcher=slurm hydra.launcher.partition=<yours> controller.horizon=3,5,8
defaults:
  - override /hydra/launcher: submitit_slurm

hydra:
  launcher:
    timeout_min: 60
    cpus_per_task: 2
    mem_gb: 4
    tasks_per_node: 1
    nodes: 1
    array_parallelism: 64
