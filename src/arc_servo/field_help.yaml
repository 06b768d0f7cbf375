# What each scenario field means, in a few words: the descriptions of the nodes' ROS
# parameters (arc_servo_ros.params, shown by a parameter service). Loaded as arc_servo.limits.FIELD_HELP.
plant.order: plant order n
plant.regressors: formulas of Y_1..Y_p in x1..xn
plant.disturbance: formula of Delta(x, t) (simulation truth)
plant.a: true a_i
plant.b: true b > 0
plant.backlash.m: true backlash slope m > 0
plant.backlash.B_r: true right crossing B_r > 0
plant.backlash.B_l: true left crossing B_l < 0
plant.x0: initial state
plant.w0: initial backlash output w(0)
plant.u0: initial command u(0)
plant.substeps: RK4 steps per period
controller.period: sampling period T (s)
controller.lambda: lambda of (10)
controller.k_s1: gain of u_s1 (14)
controller.epsilon: epsilon of (17)
controller.gamma: diagonal of Gamma (p+2)
controller.theta0: theta_hat(0), inside Omega (p+2)
controller.robust: 'robust term: sampled | remark1 | none'
controller.loop_delay: samples of loop delay the gain cap allows
controller.gain_margin: fraction of the sampled-loop stability limit used
controller.max_adapt_dt: longest interval one adaptation step covers (s)
controller.type: 'control law: arc | pid | inverse (docs/baselines.md)'
pid.kp: PID proportional gain on e = x1 - yd
pid.ki: PID integral gain
pid.kd: PID derivative gain on x2 - yd_d1
pid.i_clamp: bound of the PID integral term
pid.u_max: PID output clamp
pid.antiwindup: conditional | back_calculation | none
pid.tracking_time: 'back-calculation time constant (s); 0: sqrt(kd/ki)'
inverse.k: smooth-inverse feedback gain on s (1/s)
inverse.kappa: kappa of the smooth switching
inverse.gamma: adaptation rates of [a_1..a_p, bm, bmB_r, bmB_l]
inverse.a_hat0: a_hat(0)
inverse.bm_hat0: (bm)_hat(0)
inverse.bmBr_hat0: (b m B_r)_hat(0)
inverse.bmBl_hat0: (b m B_l)_hat(0)
sensor.noise_std: white measurement noise sigma per state component
sensor.quantization: 'measurement quantization step per state component (0: none)'
sensor.seed: seed of the measurement noise
safety.u_limit: actuator limit |u| <= u_limit applied by the plant side
safety.watchdog: 'realtime: seconds without a valid command before safe_u is applied'
safety.safe_u: command applied while the watchdog has tripped
run.diverged_e_max: 'diverged once |e| = |x1 - yd| exceeds this; null: derived from the reference and x0 (docs/deviations.md, row 27)'
run.diverged_x_max: 'diverged once |x_i| exceeds entry i (n entries); null: derived from the reference, x0 and lambda (row 27)'
run.diverged_saturation_time: 'diverged once u stays beyond safety.u_limit longer than this (s); null: 1/(2 (mb)_min k_s1) (row 27)'
run.degraded_on_time: 'realtime: a run with a smaller fraction of commands on time is marked degraded'
run.degraded_stall: 'realtime: a run with a longer plant cycle (s) is marked degraded'
run.degraded_trips: 'realtime: a run with more watchdog trips is marked degraded'
