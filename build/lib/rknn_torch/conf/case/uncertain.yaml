# A time-varying true parameter, estimated online by the RK estimator (sections 5.1.3, 5.2.3).
name: uncertain
noise_std: []
param_laws: ${plant.uncertain}
estimate: ${plant.uncertain_estimate}
