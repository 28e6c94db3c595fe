# The step scenario of issue 17 (self-tuning): the network changes in three steps and the
# tuner is told only the first one,
#   t in [0, 60) s:    N = 40 flows, C = 250 packets/s, Tp = 0.3 s   (p0 = 0.10 at q0 = 100)
#   t in [60, 120) s:  N = 60                                        (p0 = 0.23)
#   t in [120, 180) s: C = 400 packets/s                             (p0 = 0.15)
#   t in [180, 240) s: Tp = 0.5 s                                    (p0 = 0.08)
# The fixed design for the first network stays certified stable on all four (spectral
# abscissa -0.63, -0.31, -0.45, -0.25 1/s: slower in every later segment), and its
# feed-forward p0 = 0.10 is the first segment's; an adaptive tuner has to notice the
# changes by itself (docs/tuning.md, section 17).
#
#   aqm simulate --config config/steps.yaml              # the fixed design, in-process
#   aqm simulate --config config/steps.yaml --model flows
#
# The sections are /**/<node>: they apply to the node in any namespace.
/**/aqm_plant:
  ros__parameters:
    N: 40.0
    C: 250.0
    Tp: 0.3
    model: fluid
    scenario: steps
    step_N_times: [60.0]
    step_N_values: [60.0]
    step_C_times: [120.0]
    step_C_values: [400.0]
    step_Tp_times: [180.0]
    step_Tp_values: [0.5]
    buffer: 1000.0
    dt: 0.001
    sample_period: 0.01
    # lockstep: the plant waits for the controller's answer to every sample
    real_time_factor: 0.0
    duration: 240.0
    q_init: 0.0
    W_init: 1.0
    p_init: 0.0
    seed: 1

/**/aqm_pid_controller:
  ros__parameters:
    use_sim_time: true
    law: pid
    # for the baselines (--law pi_hollot | pie | red), set for q0 = 100 packets on the
    # first network: the capacity the controller knows (PIE's queue delay q/C, RED's
    # arrivals), Hollot's PI sample period, PIE's target delay q0/C and RED's thresholds
    C: 250.0
    sample_period: 0.01
    pie:
      target: 0.4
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
    # the tuner's clock is the wall clock: it times nothing in simulated time
    use_sim_time: false
    # told only the first network
    N: 40.0
    C: 250.0
    Tp: 0.3
    q0: 100.0
    coefficients: derived
    # the digital loop it designs for: the plant's sample period and the controller's filter
    sample_period: 0.01
    latency: 0.0
    controller_node: aqm_pid_controller
    auto_push: true
