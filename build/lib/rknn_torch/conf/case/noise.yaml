# Additive Gaussian measurement noise at the paper's levels (sections 5.1.2, 5.2.2).
name: noise
noise_std: ${plant.noise_std}
param_laws: {}
estimate: []
