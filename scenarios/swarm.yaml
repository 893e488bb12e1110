# A swarm of the paper's Example 2 (issue #22): M wing-rock aircraft (default 1000), one common nominal
# controller, local adaptation, realtime at the paper's dt = 0.05 s. Everything but the agents is
# scenarios/wingrock.yaml; the agents are generated once, seeded, when the scenario is resolved
# (cmda.scenario.generate): W_i = s_i Wbar (1 + 0.05 n_i), s_i uniform in [4, 6] (the paper's agents are
# 5 Wbar and 6 Wbar), x0 uniform in the middle half of X. Fewer agents: `cmda run scenarios/swarm.yaml
# --agents 100`. Hosted 250 agents per process by default for M > 16 (runtime.agents_per_process: auto).
name: swarm
description: M wing-rock agents (paper Example 2) with seeded random weights around Wbar and initial states in X.
dt: 0.05
steps: 300
seed: 0
model:
  kind: linear
  A: [[1.0, 0.05], [0.0, 1.0]]
  B: [[0.0], [0.05]]
features:
  kind: wingrock
  threshold: auto          # 0.1 * max_{x in X} ||beta(x)||_inf
  threshold_fraction: 0.1
  # States and input are in degrees (x0, X, U of the paper); the feature basis and W are the
  # paper's, on radians: phi = sat(beta(x in rad)), W phi in rad/s^2 (with beta in degrees the
  # disturbance exceeds U and both controllers diverge, docs/reproduction.md). The unit conversion
  # sits on the disturbance, not on phi: the plant sees (180/pi) W phi in deg/s^2, so the adaptive
  # law runs on the paper's phi with the paper's epsilon (scaling phi instead would turn eps = 1
  # into eps = (pi/180)^2 = 3.05e-4 in the paper's units). K learns -(180/pi) W.
  input_scale: 0.017453292519943295       # pi/180: degrees -> radians
  disturbance_scale: 57.29577951308232    # 180/pi: rad/s^2 -> deg/s^2, applied to W (and to w_bound)
# Names and units (figures, dashboard, the xarray results). The paper writes the roll angle delta_t;
# phi is the name the project uses. The input drives the roll rate (x2+ = x2 + dt (u + W phi)): a roll
# acceleration in deg/s^2. The features are the paper's beta on radians (input_scale), saturated.
names:
  states:
    - {name: phi, label: roll angle, unit: deg}
    - {name: p, label: roll rate, unit: deg/s}
  inputs:
    - {name: u, label: roll acceleration command, unit: deg/s^2}
  features:
    - {name: phi, label: "sat(phi), radians", unit: rad}
    - {name: p, label: "sat(p), radians", unit: rad/s}
    - {name: "|phi| p", label: "sat(|phi| p), radians", unit: rad^2/s}
    - {name: "|p| phi", label: "sat(|p| phi), radians", unit: rad^2/s}
    - {name: "phi^3", label: "sat(phi^3), radians", unit: rad^3}
constraints:
  x: {lo: [-30.0, -15.0], hi: [30.0, 15.0]}
  u: {lo: [-60.0], hi: [60.0]}
equilibrium: {x: [0.0, 0.0], u: [0.0]}
governor: {horizon: 100, Q: 1.0, R: 0.1}
# The Remark-1 tube (auto tightening from w_bound) is empty for these W: the matched apparent
# disturbance alone needs more input than U' leaves (cmda check scenarios/wingrock_tube.yaml
# shows the construction where it fits). The paper's file keeps X_r = X and U_r = U'.
tightening: {mode: none}
mpc: {horizon: 20, Q: 1.0, R: 0.1, Qf: lqr, beta: 1.0, terminal: equilibrium}   # paper: beta ||x_N - x_e||^2_Qf
adaptation: {Gamma: 1.5, epsilon: 1.0}
# Hosts of many agents send one observation batch per turn and get one command batch per coordinator tick
# (docs/protocol.md, "Host batches"): 36 % less CPU per agent-step at M = 100 (benchmarks/swarm.py).
runtime: {host_messages: true}
agents:
  count: 1000                # M (cmda run/check --agents M)
  id_prefix: a               # a1 .. aM
  seed: 0
  x0: {within: 0.5}          # uniform in centre(X) +- 0.5 halfwidth(X)
  W:
    base: [[0.1414, 0.5504, -0.0624, 0.0095, 0.0215]]   # Wbar = W(1) / 5 of the paper
    scale: [4.0, 6.0]
    spread: 0.05
    w_bound_margin: 1.01     # the coordinator knows ||W_i||_F to 1 %
