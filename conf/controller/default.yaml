# RK-NN controller (paper section 4). Values the paper gives: S = 2, K = 5, the feature lists.
# The rest are our defaults (see README "Defaults and how they were chosen").
horizon: 5
neurons: 2
T_c: 1.0
lam: null  # λ per input on scaled u; null → 0.01 each
bound_penalty: 100.0  # κ on scaled inputs outside [0, 1]; 0 → eq. (2) exactly
features: null  # null → the paper's list for the plant
preview: false  # true: r[n+1..n+K] known ahead (eq. 2 literally)
feature_source: filtered
sigma0: 4.0
center_scale: 0.5
weight_scale: 0.0
correction: true
correction_reg: 1.0e-8
correction_order: paper
init: null
lm:
  mu0: 0.01
  mu_min: 1.0e-8
  mu_max: 1.0e8
  iterations: 1
  accept_ratio: 1.0e-4
  epsilon: 0.0
  jacobian: structured
  damping: relative
  damping_floor: 1.0e-6
  max_step: 1.0  # cap on ‖ΔΘ‖ (trust-region radius; 0 = none)
  stall_patience: 200  # restart a network whose μ sat at mu_max this many steps (0 = never)
