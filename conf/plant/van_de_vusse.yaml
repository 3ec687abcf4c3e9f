# Van de Vusse reactor, paper section 5.2. Scenario data of the paper (section 5.2.1–5.2.3):
name: van_de_vusse
noise_std: [0.01, 0.001]  # mol/l on C_B, K on T (section 5.2.2)
uncertain:  # C_A0(t) = 5 + 0.5 sin(2πt/10), t in h (section 5.2.3)
  C_A0: {offset: 5.0, amplitude: 0.5, period: 10.0}
uncertain_estimate: [C_A0]
uncertain_reference: [0.95, 407.25]  # mol/l, K
uncertain_steps: 4000  # 40 h, four periods of C_A0
# Shapes chosen to resemble Fig. 17 and Fig. 19 (the paper gives no formulas): a staircase on
# C_B with T held at 407.25 K, switching every 10 h; a sinusoid on C_B with T constant.
staircase:
  times: [0, 10, 20, 30, 40]  # h
  levels: [[0.95, 1.0, 0.95, 0.9, 0.95], [407.25]]  # mol/l, K
  steps: 5000  # 50 h
sinusoid:
  offset: [0.95, 407.25]
  amplitude: [0.05, 0.0]
  period: [10.0, 10.0]  # h
  steps: 5000
constant:
  value: [1.0, 407.25]
  steps: 1000
# pretraining (pretrain.fit_start=pi): six neurons (with four the validation early δu share is
# 0.35×, with six 0.31×) and the preview errors pe<q>_<k> among the features. Without the previews
# the selection refuses every fit (the lowest validation δu share, 0.62×, is 15 % worse in one
# validation environment) and the checkpoint is the cold start; with them it keeps the fit from the
# PI law (no validation environment worse). Measured (scripts/warmstart_compare.py, B = 64): early
# δu shares 0.31–0.54× the cold start's on the paper's staircases, no final tracking metric worse,
# frozen network 0.19 % (the cold start's 5.56 %); but T's coupling error over one set-point change
# 1.5× the cold start's, the sinusoid's and the uncertain case's late δu shares 5× and 50× (of 4e-4
# or less), and on the held-out staircase inside the spread of the cold starts (docs/pretraining.md)
pretrain_neurons: 6
pretrain_preview: true
