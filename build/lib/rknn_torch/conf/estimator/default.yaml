# The RK parameter estimator (eqs. 37–44), active only where the case estimates parameters.
# Every default lives in the schema (rknn_torch/config.py: EstimatorConfig); put here only what a
# variant changes.
