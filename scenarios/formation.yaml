# Interacting agents (issue #27): four planar vehicles (double integrators, dt = 0.1 s) at the corners of
# a square fly to the opposite corners, so their reference paths all cross the centre. Each feels its own
# matched disturbance W_i sin t (per axis, unknown to the coordinator but for w_bound) and adapts to it
# locally. The central MPC solves the four together (coordinator/coupling.py): a separation of 1 m
# between every pair, a shared budget on the summed 1-norms of the applied accelerations, and a small
# consensus cost on the velocities. docs/coupling.md states the method, its tightening and its limits.
name: formation
description: Four planar vehicles swap corners through the centre, kept 1 m apart under a shared input budget.
dt: 0.1
steps: 120
seed: 0
model:
  kind: linear
  A: [[1.0, 0.0, 0.1, 0.0], [0.0, 1.0, 0.0, 0.1], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
  B: [[0.005, 0.0], [0.0, 0.005], [0.1, 0.0], [0.0, 0.1]]
features: {kind: sin_t}
names:
  states:
    - {name: px, label: east position, unit: m}
    - {name: py, label: north position, unit: m}
    - {name: vx, label: east velocity, unit: m/s}
    - {name: vy, label: north velocity, unit: m/s}
  inputs:
    - {name: ax, label: east acceleration command, unit: m/s^2}
    - {name: ay, label: north acceleration command, unit: m/s^2}
  features:
    - {name: sin t, label: periodic disturbance, unit: dimensionless}
constraints:
  x: {lo: [-6.0, -6.0, -4.0, -4.0], hi: [6.0, 6.0, 4.0, 4.0]}   # no state constraint in the MPC (the paper's): room for the detours
  u: {lo: [-2.0, -2.0], hi: [2.0, 2.0]}
equilibrium: {x: [0.0, 0.0, 0.0, 0.0], u: [0.0, 0.0]}
governor: {horizon: 80, Q: 1.0, R: 1.0}
tightening: {mode: none}
mpc: {horizon: 20, Q: [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 0.1, 0], [0, 0, 0, 0.1]], R: 0.1, Qf: lqr}
adaptation: {Gamma: 0.2, epsilon: 1.0}   # slow on purpose: the residual u^a + W phi lasts
agents:
  - {id: v1, x0: [-4.0, -4.2, 0.0, 0.0], equilibrium: {x: [4.0, 4.0, 0.0, 0.0], u: [0.0, 0.0]},
     W: [[0.25], [-0.15]], w_bound: 0.3}
  - {id: v2, x0: [4.0, -3.8, 0.0, 0.0], equilibrium: {x: [-4.0, 4.0, 0.0, 0.0], u: [0.0, 0.0]},
     W: [[-0.15], [0.25]], w_bound: 0.3}
  - {id: v3, x0: [4.2, 4.0, 0.0, 0.0], equilibrium: {x: [-4.0, -4.0, 0.0, 0.0], u: [0.0, 0.0]},
     W: [[0.2], [0.2]], w_bound: 0.3}
  - {id: v4, x0: [-3.8, 4.0, 0.0, 0.0], equilibrium: {x: [4.0, -4.0, 0.0, 0.0], u: [0.0, 0.0]},
     W: [[-0.25], [-0.1]], w_bound: 0.3}
couplings:
  - name: apart
    kind: separation
    output: [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]]   # C x: the position
    d_min: 1.0
  - name: budget
    kind: input_budget
    total: 10.0               # m/s^2, summed |ax| + |ay| of the four applied inputs per step
  - name: flock
    kind: consensus
    output: [[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]   # the velocities agree
    weight: 0.05
