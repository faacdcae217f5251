# expect: discretization.step
name: hostile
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
  step: .nan
  lagrangian: trapezoidal
  force: trapezoidal
