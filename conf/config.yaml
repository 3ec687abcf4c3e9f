# Root config of a run: `python scripts/run.py` (three tanks, nominal, staircase).
# Groups mirror the architecture; experiment/ holds the paper's eight scenarios.
defaults:
  - run_schema
  - plant: three_tank
  - case: nominal
  - reference: staircase
  - controller: default
  - estimator: default
  - logger: tensorboard
  - _self_
  - launcher: null
  - experiment: null

# Every other key's default is in the schema (rknn_torch/app/schema.py: RunConfig).
name: ${plant.name}_${case.name}_${reference.kind}

hydra:
  run:
    dir: outputs/runs/${now:%Y-%m-%d_%H-%M-%S-%f}_${name}
  sweep:
    dir: outputs/multirun/${now:%Y-%m-%d_%H-%M-%S-%f}
    # job directories (and TensorBoard runs) named by their number and what the command line set
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
  job:
    chdir: false
    config:
      override_dirname:
        exclude_keys: [launcher, logger, logger.tensorboard, logger.figures, logger.progress, hydra.sweep.dir]
  callbacks:
    sweep_summary:
      _target_: rknn_torch.app.sweep.SweepSummaryCallback
