# expect: 4: agents
name: paper_triangle
dimension: 2
agents: 200001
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
  velocities: [[2.80, -2.90], [0.19, 2.07], [-0.67, 1.67]]
horizon: 10.0
