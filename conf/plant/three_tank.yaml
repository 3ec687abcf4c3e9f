# Three-tank system, paper section 5.1. Scenario data of the paper (section 5.1.1–5.1.3):
name: three_tank
noise_std: [0.05, 0.05]  # m, on y1 and y2 (section 5.1.2)
uncertain:  # az13(t) = 0.52 + 0.28 sin(2πt/150), t in s (section 5.1.3)
  az13: {offset: 0.52, amplitude: 0.28, period: 150.0}
uncertain_estimate: [az13]
uncertain_reference: [0.25, 0.2]  # m
uncertain_steps: 600  # s (four periods of az13)
# Shapes chosen to resemble Fig. 8 and Fig. 11 (the paper gives no formulas): r1 a staircase
# over 0–800 s with r2 = 0.15 m; sinusoids on both levels.
staircase:
  times: [0, 160, 320, 480, 640]  # s
  levels: [[0.15, 0.2, 0.25, 0.3, 0.2], [0.15]]  # m
  steps: 800
sinusoid:
  offset: [0.2, 0.15]  # m
  amplitude: [0.05, 0.03]  # m
  period: [200.0, 300.0]  # s
  steps: 800
constant:
  value: [0.25, 0.2]  # m
  steps: 400
# Pretraining (docs/pretraining.md): the slowest open-loop time constant is about 170 s (steps);
# holds of 40–100 steps never let a level settle, and a network fitted on them holds y2 worse
# while y1 steps than one fitted on 40–800-step holds in runs of 900 (ISE 2.57× against 1.61×
# the cold start's), which give the fit transients and settled levels both.
pretrain_hold: [40, 800]
pretrain_steps: 900
