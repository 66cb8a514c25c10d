controller: bsmc
gains:
  mu: [3.393468141458356, 54.88460216947891, 92.62640518137279]
  eta: [643.993449502279, 854.3454059252012, 765.8503048527292]
  c1: [131.94648964781493, 3.810023578081204, 0.9652799935042983]
  c2: [2.956370836991712, 10.977002538473306, 6.305891043447668]
  phi: 1.0
tuned:
  controller: bsmc
  scenarios: [3]
  cost: ise
  effort_weight: 0.0
  multi_objective: false
  max_torque: null
  trajectory: {kind: pick, cycle_time: 0.8, up: 0.025, across: 0.305, down: 0.025,
    dwell: 0.1, z: -0.7}
  start: home
  duration: 10.0
  disturbance: paper
  disturbance_scale: 1.0
  formulation: ode
  drive:
    3: {tau_max: 30.0, delay: true, velocity: plant, velocity_filter_hz: 100.0, mismatch_m1: 1.0,
      mismatch_m_b: 1.0, mismatch_I_ly: 1.0, coulomb_eps: 0.01}
  robust: null
  requirements_stated: [settle<=0.05]
  settings:
    3: {sample_rate: 1000.0, soft_start: null}
  ran: {3: ode+rk4 (h = 1 ms)}
  value: 1.9514131328732145e-07
  per_scenario: {3: 1.9514131328732145e-07}
  study: bsmc-s3-ise-req547535-pick0.8
  storage: journal:runs/optuna-journal.log
  trial: 225
  trials_complete: 238
  meets_requirements: true
  requirements:
  - {scenario: 3, metric: ise, joint: all, unit: rad^2 s, value: 1.9514131328732145e-07,
    baseline: 1.5233325160364411e-05, bound: null, verdict: better}
  - {scenario: 3, metric: conv, joint: 1, unit: s, value: 0.0, baseline: 0.0, bound: 0.001,
    verdict: same}
  - {scenario: 3, metric: conv, joint: 2, unit: s, value: 0.0, baseline: 9.814, bound: 9.815,
    verdict: better}
  - {scenario: 3, metric: conv, joint: 3, unit: s, value: 0.0, baseline: 9.689, bound: 9.69,
    verdict: better}
  - {scenario: 3, metric: rms, joint: 1, unit: rad, value: 8.276863431034111e-05,
    baseline: 0.00010369742516280718, bound: 0.00010480112258796997, verdict: better}
  - {scenario: 3, metric: rms, joint: 2, unit: rad, value: 8.343947027745569e-05,
    baseline: 0.0009736980245145196, bound: 0.000975671722539034, verdict: better}
  - {scenario: 3, metric: rms, joint: 3, unit: rad, value: 7.626270009720292e-05,
    baseline: 0.0007591754299854438, bound: 0.0007609346054154292, verdict: better}
  - {scenario: 3, metric: peak, joint: 1, unit: N m, value: 19.26434710851581, baseline: 18.496226954223697,
    bound: 30.0, verdict: worse}
  - {scenario: 3, metric: peak, joint: 2, unit: N m, value: 14.682877927090523, baseline: 14.52117724086902,
    bound: 30.0, verdict: worse}
  - {scenario: 3, metric: peak, joint: 3, unit: N m, value: 13.366998293804386, baseline: 14.469966696380437,
    bound: 30.0, verdict: better}
  - {scenario: 3, metric: settle, joint: all, unit: s, value: 0.0, baseline: null,
    bound: 0.05, verdict: better}
  - {scenario: 3, metric: overshoot, joint: all, unit: m, value: 1.820637961835736e-06,
    baseline: 0.00019706227059479442, bound: null, verdict: better}
  - {scenario: 3, metric: cart_peak, joint: all, unit: m, value: 9.628971838380348e-05,
    baseline: 0.0008839727687095467, bound: null, verdict: better}
model: {g: 9.81, m1: 0.416, m2: 0.39, mp: 0.3, R: 0.266, r: 0.04, L1: 0.3, L2: 0.8,
  I_ly: 0.012479999999999998, m_load: 0.0}
