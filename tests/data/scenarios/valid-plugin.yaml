# Plug-in model (an ODE integrated by RK4) and plug-in features from tests/unit/cmda/plugin_example.py.
name: pendulum
dt: 0.1
steps: 5
model: {kind: plugin, function: "plugin_example:pendulum_ode", state_dim: 2, input_dim: 1, substeps: 4, params: {g_over_l: 4.0}}
features: {kind: plugin, function: "plugin_example:trig_features", feature_dim: 3, params: {omega: 2.0}}
constraints:
  x: {lo: [-3.0, -5.0], hi: [3.0, 5.0]}
  u: {lo: [-10.0], hi: [10.0]}
equilibrium: {x: [0.0, 0.0], u: [0.0]}
governor: {horizon: 30}
tightening: {mode: given, x: {lo: [-3.0, -5.0], hi: [3.0, 5.0]}, u: {lo: [-9.0], hi: [9.0]}}
mpc: {horizon: 10, Qf: 10.0}
adaptation: {Gamma: 1.0, epsilon: 1.0}
agents:
  - {id: p1, x0: [1.0, 0.0], W: [[0.5, 0.1, -0.2]], w_bound: 0.6}
