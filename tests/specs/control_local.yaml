# The explicit-local pentagon with control inputs and run-time masses and gains (issue 13).
name: control_local
dimension: 2
agents:
  - {mass: 1.0}
  - {mass: 2.5}
  - {mass: 0.5}
  - {mass: 1.5}
  - {mass: 3.0}
graph:
  edges: [[0, 1], [1, 2], [2, 3], [3, 4], [4, 0], [0, 2], [0, 3]]
potential:
  type: distance
  distance: [5.0, 4.0, 6.0, 5.5, 4.5, 7.0, 8.0]
force:
  type: consensus
  gain: [1.0, 0.5, 2.0, 1.5, 0.8, 1.2, 0.3]
discretization:
  step: 0.004
  lagrangian: trapezoidal
  force: right
initial:
  positions: [[0, 0], [5, 1], [7, 5], [3, 8], [-2, 4]]
  velocities: [[1, -1], [0.5, 0.2], [-0.3, 0.8], [0.2, -0.5], [-1, 0.4]]
horizon: 4.0
control: {type: force}
runtime: [m, w]
