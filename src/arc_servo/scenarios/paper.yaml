# The simulation example of Section IV of the paper, every number in one place.
# Entries the paper leaves open or gets wrong are marked "CHOICE" or "FIX";
# docs/deviations.md gives the reason for each.
name: paper
description: >-
  Section IV: second-order nonlinear plant behind a backlash (m = 1.2, B_r = 0.5,
  B_l = -0.8), disturbance 0.05 sin t, sum-of-sines reference, T = 1 ms.
plant:                       # the truth: unknown to the controller
  order: 2
  regressors:                # Y_1, Y_2 of Section IV (known to the controller)
    - (1 - exp(-x1)) / (1 + exp(-x1))
    - x2 * sin(x1)
  disturbance: 0.05 * sin(t) # Delta(x, t)
  a: [1.0, -2.0]
  b: 1.0
  backlash: {m: 1.2, B_r: 0.5, B_l: -0.8}
  x0: [0.1, 1.0]
  u0: 0.0
  w0: 0.0                    # CHOICE: paper silent; at rest inside the gap
  substeps: 4                # RK4 steps per control period
bounds:                      # what the controller knows (Assumptions 1, 2, 4; eq. 8)
  a_min: [0.5, -3.0]
  a_max: [1.5, -1.0]
  b_min: 0.5
  b_max: 1.5
  m_min: 0.5
  m_max: 1.8
  mBr_min: 0.1
  mBr_max: 1.2
  mBl_min: -1.5
  mBl_max: -0.5
  B0: 0.05
  delta_d: 1.05              # CHOICE: midpoint split, b_max * max|mB_r + mB_l| / 2
  delta_Delta: 2.075         # CHOICE: b_max * ((mB_r)_max - (mB_l)_min) / 2 + B0
controller:
  period: 0.001              # T = 1 ms
  lambda: 20.0               # CHOICE: paper silent
  k_s1: 8.0
  epsilon: 0.01
  gamma: [10.0, 10.0, 10.0, 10.0]   # FIX: paper writes 10 I_3; theta has p + 2 = 4 entries
  theta0: {m_hat: 1.0, b_hat: 1.0, a_hat: [1.0, -2.0], d_c_hat: 0.0}  # CHOICE: "m_hat(0) = 1", rest at box centres
  robust: sampled            # CHOICE: sampled-data u_s2; 'remark1' is (18) literally
  loop_delay: 1
  gain_margin: 0.5
  max_adapt_dt: 0.005
trajectory:
  type: sines
  amplitudes: [0.5, 0.5, 0.5, 0.5]
  frequencies: [1.0, 1.6, 2.7, 3.5]  # rad/s
  phases: [0.0, 0.0, 0.0, 0.0]
run:
  duration: 20.0
  transient: 2.0             # metrics window: t >= 2 s
