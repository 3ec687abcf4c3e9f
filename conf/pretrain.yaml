# Offline pretraining of the RK-NN weights on the nominal RK model:
#   python scripts/pretrain.py plant=van_de_vusse
# then warm-start any run or sweep with controller.init=<printed checkpoint path>.
# Reuses the run's plant/case/controller/estimator/logger groups; see rknn_torch/app/pretrain/.
defaults:
  - pretrain_schema
  - plant: three_tank
  - case: nominal  # or noise (the plant's measurement noise during pretraining)
  - controller: default
  - estimator: default
  - logger: tensorboard
  - _self_

# Every other key's default is in the schema (rknn_torch/app/pretrain/settings.py: PretrainConfig and
# PretrainSettings, with what each setting does beside it).
name: pretrain_${plant.name}_${case.name}

hydra:
  run:
    dir: outputs/pretrain/${now:%Y-%m-%d_%H-%M-%S-%f}_${plant.name}
  job:
    chdir: false
