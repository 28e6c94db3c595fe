# The paper's example (section 4): the controller is tuned on the nominal network
# known to it (N = 50 flows, C = 300 packets/s, Tp = 0.2 s, q0 = 100 packets) and
# runs on the real plant (N = 40, C = 250 packets/s, Tp = 0.3 s).
#
# One file for the three nodes: pass it to each with
#   aqm_plant --ros-args --params-file config/paper_example.yaml
# (and the same for aqm_pid_controller and aqm_tuner); `aqm run` and
# `aqm simulate` read it too.  The sections are /**/<node>: they apply to the node
# in any namespace (`-r __ns:=/router1`), as rcl matches them.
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
    # lockstep: the plant waits for the controller's answer to every sample
    real_time_factor: 0.0
    duration: 60.0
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
