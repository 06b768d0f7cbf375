# Parameters of every node for the paper scenario (realtime, 20 s), as written by
#   arc-servo params --scenario paper --mode realtime --duration 20 --bag bags/manual --out <this file>
# Use with: <node> --ros-args --params-file ros2_ws/src/arc_servo_ros/config/params.yaml
plant_sim:
  ros__parameters:
    mode: realtime
    period: 0.001
    duration: 20.0
    use_sim_time: false
    plant.order: 2
    plant.regressors:
    - (1 - exp(-x1)) / (1 + exp(-x1))
    - x2 * sin(x1)
    plant.disturbance: 0.05 * sin(t)
    plant.a:
    - 1.0
    - -2.0
    plant.b: 1.0
    plant.backlash.m: 1.2
    plant.backlash.B_r: 0.5
    plant.backlash.B_l: -0.8
    plant.x0:
    - 0.1
    - 1.0
    plant.w0: 0.0
    plant.u0: 0.0
    plant.substeps: 4
arc_controller:
  ros__parameters:
    mode: realtime
    period: 0.001
    duration: 20.0
    use_sim_time: false
    plant.order: 2
    plant.regressors:
    - (1 - exp(-x1)) / (1 + exp(-x1))
    - x2 * sin(x1)
    bounds.a_min:
    - 0.5
    - -3.0
    bounds.a_max:
    - 1.5
    - -1.0
    bounds.b_min: 0.5
    bounds.b_max: 1.5
    bounds.m_min: 0.5
    bounds.m_max: 1.8
    bounds.mBr_min: 0.1
    bounds.mBr_max: 1.2
    bounds.mBl_min: -1.5
    bounds.mBl_max: -0.5
    bounds.B0: 0.05
    bounds.delta_d: 1.05
    bounds.delta_Delta: 2.075
    controller.period: 0.001
    controller.lambda: 20.0
    controller.k_s1: 8.0
    controller.epsilon: 0.01
    controller.gamma:
    - 10.0
    - 10.0
    - 10.0
    - 10.0
    controller.theta0:
    - 1.0
    - 1.0
    - -2.0
    - 0.0
    controller.robust: sampled
    controller.loop_delay: 1
    controller.gain_margin: 0.5
    controller.max_adapt_dt: 0.005
trajectory:
  ros__parameters:
    mode: realtime
    period: 0.001
    duration: 20.0
    use_sim_time: false
    order: 2
    trajectory.type: sines
    trajectory.amplitudes:
    - 0.5
    - 0.5
    - 0.5
    - 0.5
    trajectory.frequencies:
    - 1.0
    - 1.6
    - 2.7
    - 3.5
    trajectory.phases:
    - 0.0
    - 0.0
    - 0.0
    - 0.0
recorder:
  ros__parameters:
    bag: bags/manual
    config_json: '{"bounds": {"B0": 0.05, "a_max": [1.5, -1.0], "a_min": [0.5, -3.0],
      "b_max": 1.5, "b_min": 0.5, "delta_Delta": 2.075, "delta_d": 1.05, "mBl_max":
      -0.5, "mBl_min": -1.5, "mBr_max": 1.2, "mBr_min": 0.1, "m_max": 1.8, "m_min":
      0.5}, "controller": {"epsilon": 0.01, "gain_margin": 0.5, "gamma": [10.0, 10.0,
      10.0, 10.0], "k_s1": 8.0, "lambda": 20.0, "loop_delay": 1, "max_adapt_dt": 0.005,
      "period": 0.001, "robust": "sampled", "theta0": [1.0, 1.0, -2.0, 0.0]}, "description":
      "Section IV: second-order nonlinear plant behind a backlash (m = 1.2, B_r =
      0.5, B_l = -0.8), disturbance 0.05 sin t, sum-of-sines reference, T = 1 ms.",
      "name": "paper", "plant": {"a": [1.0, -2.0], "b": 1.0, "backlash": {"B_l": -0.8,
      "B_r": 0.5, "m": 1.2}, "disturbance": "0.05 * sin(t)", "order": 2, "regressors":
      ["(1 - exp(-x1)) / (1 + exp(-x1))", "x2 * sin(x1)"], "substeps": 4, "u0": 0.0,
      "w0": 0.0, "x0": [0.1, 1.0]}, "run": {"duration": 20.0, "transient": 2.0}, "trajectory":
      {"amplitudes": [0.5, 0.5, 0.5, 0.5], "frequencies": [1.0, 1.6, 2.7, 3.5], "phases":
      [0.0, 0.0, 0.0, 0.0], "type": "sines"}}'
    graph_json: '{"mode": "realtime"}'
    source: manual
    use_sim_time: false
