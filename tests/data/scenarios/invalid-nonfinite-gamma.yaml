# expect: adaptation.Gamma[0][0]: expected a finite number, got nan
name: wr-test
dt: 0.05
steps: 20
model:
  kind: linear
  A: [[1.0, 0.05], [0.0, 1.0]]
  B: [[0.0], [0.05]]
features: {kind: wingrock, threshold: auto, threshold_fraction: 0.1, input_scale: 0.017453292519943295, output_scale: 57.29577951308232}
constraints:
  x: {lo: [-30.0, -15.0], hi: [30.0, 15.0]}
  u: {lo: [-60.0], hi: [60.0]}
equilibrium: {x: [0.0, 0.0], u: [0.0]}
governor: {horizon: 100, Q: 1.0, R: 0.1}
tightening: {mode: none}
mpc: {horizon: 20, Q: 1.0, R: 0.1, Qf: lqr, beta: 1.0}
adaptation: {Gamma: [[.nan]], epsilon: 1.0}
agents:
  - id: a1
    x0: [-10.0, 6.0]
    W: [[0.7070, 2.7520, -0.3120, 0.0475, 0.1075]]
    w_bound: 2.87
  - id: a2
    x0: [10.0, -10.0]
    W: [[0.8484, 3.3024, -0.3744, 0.0570, 0.1290]]
    w_bound: 3.44
