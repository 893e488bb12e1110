# Two inputs, a full Gamma matrix, diagonal shortcuts and per-agent overrides.
name: two-input
dt: 0.1
steps: 5
model:
  kind: linear
  A: [[1.0, 0.1], [0.0, 1.0]]
  B: [[0.1, 0.0], [0.0, 0.1]]
features: {kind: wingrock, threshold: 5.0}
constraints:
  x: {lo: [-10.0, -10.0], hi: [10.0, 10.0]}
  u: {lo: [-5.0, -5.0], hi: [5.0, 5.0]}
equilibrium: {x: [0.0, 0.0], u: [0.0, 0.0]}
governor: {horizon: 30, Q: [1.0, 2.0], R: [[0.5, 0.1], [0.1, 0.5]]}
tightening: {mode: none}
mpc: {horizon: 10, Q: 1.0, R: 0.1, Qf: [[2.0, 0.0], [0.0, 2.0]], beta: 2.0, max_iter: 50}
adaptation: {Gamma: [[1.0, 0.3], [0.3, 0.8]], epsilon: 0.5}
agents:
  - id: left
    x0: [1.0, 2.0]
    W: [[0.1, 0.2, 0.0, 0.0, 0.0], [0.0, 0.0, 0.1, 0.0, 0.0]]
    w_bound: 0.3
  - id: right_2
    x0: [-15.0, 0.0]
    W: [[0.0, 0.0, 0.0, 0.0, 0.1], [0.1, 0.0, 0.0, 0.0, 0.0]]
    w_bound: 0.2
    constraints:
      x: {lo: [-20.0, -10.0], hi: [20.0, 10.0]}
      u: {lo: [-4.0, -4.0], hi: [4.0, 4.0]}
    equilibrium: {x: [1.0, 0.0], u: [0.0, 0.0]}
