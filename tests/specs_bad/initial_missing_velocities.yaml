# expect: 18: initial.velocities
name: paper_triangle
dimension: 2
agents: 3
graph:
  edges: [[0, 1], [1, 2], [0, 2]]
potential:
  type: distance
  distance: 10.0
force:
  type: consensus
  gain: 1.0
discretization:
  step: 0.005
  lagrangian: trapezoidal
  force: trapezoidal
  start: legendre
initial:
  positions:  [[5.03, -6.56], [2.02, 2.22], [-2.33, 12.28]]
horizon: 10.0
