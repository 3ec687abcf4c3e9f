# Four-state CSTR of do-mpc's examples/CSTR (Klatt & Engell), t in h, T_s = 0.005 h. The paper has
# no such case; the scenario data below are choices, documented in rknn_torch/plants/cstr.py.
name: cstr
# Modest sensor noise, 5 % of y_scale on each output (0.1 mol/l, 1 K): a few tenths of a percent
# of C_b at 0.8 mol/l and the usual resolution of a thermocouple reading.
noise_std: [0.005, 0.05]  # mol/l on C_b, K on T_R
uncertain:  # beta(t) = 1 + 0.1 sin(2πt/2), t in h: do-mpc's robust range β ∈ [0.9, 1.1]
  beta: {offset: 1.0, amplitude: 0.1, period: 2.0}
uncertain_estimate: [beta]
uncertain_reference: [0.8, 138.0]  # mol/l, °C: the steady outputs (y_offset)
uncertain_steps: 1600  # 8 h, four periods of beta
# Inside operating_range C_b ∈ [0.6, 1.0] mol/l × T_R ∈ [136, 141] °C. Holds of 0.5 h: over 4× the
# slowest open-loop time constant there (0.115 h; 0.063 h at the steady state).
staircase:
  times: [0, 0.5, 1.0, 1.5, 2.0]  # h
  levels: [[0.8, 0.9, 0.7, 0.6, 0.8], [138.0, 140.0, 137.0, 138.0, 138.0]]  # mol/l, °C
  steps: 500  # 2.5 h
sinusoid:
  offset: [0.8, 138.0]  # mol/l, °C
  amplitude: [0.1, 1.0]  # mol/l, K
  period: [2.0, 3.0]  # h
  steps: 1200  # 6 h
constant:
  value: [0.9, 139.0]  # mol/l, °C: a step from the steady state
  steps: 400  # 2 h
# pretraining (pretrain.fit_start=pi): six neurons and the preview errors pe<q>_<k> among the
# features. Measured (scripts/warmstart_compare.py, B = 64): the early δu share of F on the noise
# staircase 0.18× the cold start's (0.41× without the previews, four neurons), the frozen network's
# steady-state error 0.12 % (69.7 %) (docs/pretraining.md)
pretrain_neurons: 6
pretrain_preview: true
