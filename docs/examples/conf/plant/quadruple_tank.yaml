# The quadruple-tank process of docs/examples/quadruple_tank.py: its scenario data.
name: quadruple_tank
module: quadruple_tank  # the Python module that registers the plant (on PYTHONPATH)
noise_std: [0.05, 0.05]  # cm, on h1 and h2
uncertain:  # the valve split of pump 1 drifts by ±0.05 around 0.7, period 20 min
  gamma1: {offset: 0.7, amplitude: 0.05, period: 1200.0}
uncertain_estimate: [gamma1]
uncertain_reference: [12.4, 12.7]  # cm
uncertain_steps: 2400  # 80 min, four periods
staircase:  # both levels step together; holds of 300 s, over 3× the slowest time constant (90 s)
  times: [0, 300, 600, 900]  # s
  levels: [[12.4, 13.5, 11.5, 12.4], [12.7, 11.5, 13.5, 12.7]]  # cm
  steps: 600  # 1200 s at T_s = 2 s
sinusoid:
  offset: [12.4, 12.7]
  amplitude: [1.0, 1.0]
  period: [600.0, 900.0]  # s
  steps: 900
constant:
  value: [13.0, 13.0]
  steps: 300
