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
# pretraining (pretrain.fit_start=pi): six neurons — on the reactor's validation staircases the
# selected fit lowered the early δu share to 0.71× the cold start's with six, 0.79× with four (a
# PI pair per output), measured before the reactor's retarget; with it the selection refuses
# every fit (the best, 0.72×, is 6 % worse in one validation environment) (docs/pretraining.md)
pretrain_neurons: 6
