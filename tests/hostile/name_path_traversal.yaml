# expect: name
name: "../../etc/x"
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
