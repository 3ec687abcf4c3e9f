# No measurement noise, true parameters = nominal (sections 5.1.1, 5.2.1).
name: nominal
noise_std: []
param_laws: {}
estimate: []
