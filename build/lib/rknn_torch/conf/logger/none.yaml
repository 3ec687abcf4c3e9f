# Only metrics.json and the weights (fast; for tests and big sweeps).
tensorboard: false
figures: false
progress: false
