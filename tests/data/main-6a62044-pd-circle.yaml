controller: pd
gains:
  kp: [600.0, 600.0, 600.0]
  kd: [100.0, 100.0, 100.0]
tuned:
  controller: pd
  scenarios: [2]
  cost: ise
  effort_weight: 0.0
  multi_objective: false
  max_torque: null
  trajectory: circle
  start: home
  duration: 10.0
  disturbance: paper
  disturbance_scale: 1.0
  formulation: ode
  drive:
    2: {velocity: plant, velocity_filter_hz: 100.0, mismatch_m1: 1.0, mismatch_m_b: 1.0,
      mismatch_I_ly: 1.0, coulomb_eps: 0.01}
  robust: null
  requirements_stated: []
  settings:
    2: {sample_rate: null, soft_start: null}
  ran: {2: ode}
  value: 0.0161802307339454
  per_scenario: {2: 0.0161802307339454}
  study: pd-s2-ise-circle
  storage: journal:/tmp/s31/old/j.log
  trial: 0
  trials_complete: 4
  meets_requirements: true
  requirements:
  - {scenario: 2, metric: conv, joint: 1, value: 0.841, bound: 0.841, source: tuner}
  - {scenario: 2, metric: conv, joint: 2, value: 0.787, bound: 0.788, source: tuner}
  - {scenario: 2, metric: conv, joint: 3, value: 0.747, bound: 0.747, source: tuner}
  - {scenario: 2, metric: rms, joint: 1, value: 0.00034253027646675966, bound: 0.0003438728067432264,
    source: tuner}
  - {scenario: 2, metric: rms, joint: 2, value: 0.00026739404080205906, bound: 0.0002686614348428611,
    source: tuner}
  - {scenario: 2, metric: rms, joint: 3, value: 0.00022532835235176426, bound: 0.00022655368070411598,
    source: tuner}
model: {g: 9.81, m1: 0.416, m2: 0.39, mp: 0.3, R: 0.266, r: 0.04, L1: 0.3, L2: 0.8,
  I_ly: 0.012479999999999998, m_load: 0.0, viscous: 0.0, coulomb: 0.0}
