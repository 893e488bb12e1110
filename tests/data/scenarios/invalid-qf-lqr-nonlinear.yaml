# expect: mpc.Qf: expected a matrix for a nonlinear model
dt: 0.5
steps: 10
model: {kind: cstr, substeps: 4}
features: {kind: sin_t}
constraints:
  x: {lo: [0.0, 0.0], hi: [2.0, 2.0]}
  u: {lo: [0.0], hi: [2.0]}
equilibrium: {x: [0.2632, 0.6519], u: [0.7583]}
governor: {horizon: 240, Q: 0.5, R: 0.5}
tightening:
  mode: given
  x: {lo: [0.0, 0.0], hi: [2.0, 2.0]}
  u: {lo: [0.02], hi: [2.0]}
mpc: {horizon: 40, Q: 0.5, R: 0.5, Qf: lqr, beta: 1.0}
adaptation: {Gamma: 1.5, epsilon: 0.1}
agents:
  - {id: reactor, x0: [0.9831, 0.3918], W: 2.0, w_bound: 2.0}
runtime: {fallback: zero, deadline: 0.25, plan_buffer: false}
