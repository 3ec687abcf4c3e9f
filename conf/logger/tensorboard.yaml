tensorboard: true
figures: true
log_every: 1
progress: true
