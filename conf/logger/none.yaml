# Only metrics.json and the weights (fast; for tests and big sweeps).
tensorboard: false
figures: false
log_every: 1
progress: false
