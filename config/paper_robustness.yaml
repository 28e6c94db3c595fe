# The paper's robustness scenario (section 4): C, N and Tp are normally
# distributed random signals plus pulse trains,
#   C:  mean 250 packets/s, variance 50,   + pulse of period 60 s, amplitude 60 packets/s
#   N:  mean 45 flows,      variance 30,   + pulse of period 20 s, amplitude 10 flows
#   Tp: mean 0.8 s,         variance 0.05, + pulse of period 20 s, amplitude 0.2 s
# ("variance" taken literally, std = sqrt(variance); see docs/plant.md), each random value
# held robust_resample_period = 0.1 s (Simulink's Random Number block; `aqm compare` also runs
# the case at 5 s, where the flows are TCP connections: robustness_slow), and the controller knows C = 300 packets/s, N = 50, Tp = 0.7 s,
# q0 = 100 packets (the paper's text; Tp = 0.7 s makes R0 = 1.03 s).
# The sections are /**/<node>: they apply to the node in any namespace.
/**/aqm_plant:
  ros__parameters:
    model: fluid
    scenario: paper_robustness
    # the hold time of the random N, C, Tp [s] (docs/plant.md, "Scenarios")
    robust_resample_period: 0.1
    buffer: 1000.0
    dt: 0.001
    sample_period: 0.01
    real_time_factor: 0.0
    duration: 200.0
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
    q_ref: 100.0

/**/aqm_tuner:
  ros__parameters:
    # the tuner's clock is the wall clock: it times nothing in simulated time, and
    # following /clock (one message per loop step) cost it about 1 ms of CPU per step
    use_sim_time: false
    N: 50.0
    C: 300.0
    Tp: 0.7
    q0: 100.0
    coefficients: derived
    sample_period: 0.01
