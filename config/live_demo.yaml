# A live demo: the paper's example (config/paper_example.yaml) in real time, running
# until it is stopped, for exploring the loop from another shell with the ros2 CLI
# (README, "The nodes with a ROS 2 Jazzy install").  The plant advances against the
# wall clock and applies whatever p arrived last; the controller runs on the
# plant's /clock, which here moves at wall-clock pace (the tuner on the wall clock).
#
#   ros2 run aqm_pid_controller aqm_pid_controller --ros-args --params-file config/live_demo.yaml
#   ros2 run aqm_tuner aqm_tuner --ros-args --params-file config/live_demo.yaml
#   ros2 run aqm_plant aqm_plant --ros-args --params-file config/live_demo.yaml
#
# The sections are /**/<node>: they apply to the node in any namespace.  `aqm run`
# needs a duration: `aqm run --config config/live_demo.yaml --duration 60`.
/**/aqm_plant:
  ros__parameters:
    N: 40.0
    C: 250.0
    Tp: 0.3
    model: fluid
    scenario: constant
    buffer: 1000.0
    dt: 0.001
    sample_period: 0.01
    # real time: one sample every 10 ms of wall time, until stopped (Ctrl-C)
    real_time_factor: 1.0
    duration: 0.0
    q_init: 0.0
    W_init: 1.0
    p_init: 0.0
    seed: 1

/**/aqm_pid_controller:
  ros__parameters:
    use_sim_time: true
    law: pid
    # for the baselines (--law pi_hollot | pie | red), set for q0 = 100 packets:
    # the capacity the controller knows (PIE's queue delay q/C, RED's arrivals),
    # Hollot's PI sample period, PIE's target delay q0/C and RED's thresholds
    C: 300.0
    sample_period: 0.01
    pie:
      target: 0.3333
    red:
      min_th: 50.0
      max_th: 150.0
      max_p: 0.2
    # the tuner pushes kp, ki, kd, p_ff, q_ref and derivative_filter_tc at start-up
    q_ref: 100.0
    derivative_on: measurement
    anti_windup: back_calculation
    p_min: 0.0
    p_max: 1.0

/**/aqm_tuner:
  ros__parameters:
    # the tuner's clock is the wall clock: it times nothing in simulated time, and
    # following /clock (one message per loop step) cost it about 1 ms of CPU per step
    use_sim_time: false
    N: 50.0
    C: 300.0
    Tp: 0.2
    q0: 100.0
    coefficients: derived
    # the digital loop it designs for: the plant's sample period and the controller's filter
    sample_period: 0.01
    latency: 0.0
    controller_node: aqm_pid_controller
    auto_push: true
