# RK parameter estimator (eqs. 37–44); active only where the case estimates parameters.
params: null  # null → the case's list
gain: 1.0
min_curvature: 1.0e-10
