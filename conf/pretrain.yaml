# Offline pretraining of the RK-NN weights on the nominal RK model:
#   python scripts/pretrain.py plant=van_de_vusse
# then warm-start any run or sweep with controller.init=<printed checkpoint path>.
# Reuses the run's plant/case/controller/estimator/logger groups; see rknn_torch/pretrain.py.
defaults:
  - pretrain_schema
  - plant: three_tank
  - case: nominal  # or noise (the plant's measurement noise during pretraining)
  - controller: default
  - estimator: default
  - logger: tensorboard
  - _self_

name: pretrain_${plant.name}_${case.name}
seed: 1  # ≠ the runs' default seed 0
dtype: float64
device: cpu
threads: 1  # one intra-op thread: faster at these tensor sizes, and far faster on a busy machine

pretrain:
  batch: 128  # environments of the collecting closed loop
  steps: 300  # its sampling steps
  hold_min: 40  # random staircases: hold time per level, steps
  hold_max: 100
  range_margin: 0.25  # levels in the hull of the plant's scenario references ± 0.25 · y_scale
  r_min: null  # or an explicit range per output (physical units)
  r_max: null
  single_change: 0.5  # a switch changes one output only with this probability
  max_jump: 1.0  # a new level lies within max_jump · y_scale of the previous one (the scenarios' steps: 0.5–1)
  nominal_start: 0.25  # fraction of environments starting at the plant's documented steady state
  start_at_rest: 0.25  # fraction whose first reference equals the initial level
  u_margin: 0.02
  rounds: 1
  fit_iterations: 100  # LM iterations on the pooled K-step loss (stops early at fit_tol)
  fit_mu0: 1.0e-3
  fit_tol: 1.0e-6  # stop after 5 accepted LM steps in a row with a relative decrease below this
  fit_start: cold  # the fit starts from a default run's cold start | best (also every environment's final Θ)
  fit_samples: 4096  # random subsample of the pooled samples for the fit (0 = all)
  newton_iterations: 30
  validate_batch: 16  # scenarios of the closed-loop selection of W's scale (0 = keep the fit as is)
  validate_steps: 120
  select_scales: [0.0, 0.25, 0.5, 0.75, 1.0]  # candidates: the fit with W × α
  select_ise_tol: 0.0  # a candidate must not raise any output's early ISE above the cold start's (fraction)

hydra:
  run:
    dir: outputs/pretrain/${now:%Y-%m-%d_%H-%M-%S-%f}_${plant.name}
  job:
    chdir: false
