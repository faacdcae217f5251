# expect: potential.parameters
name: hostile
dimension: 2
agents: 3
graph:
  edges: [[0, 1], [1, 2], [0, 2]]
potential:
  type: expression
  expr: "dot(r, r)"
  parameters: {"π": 1.0}
force:
  type: consensus
  gain: 1.0
discretization:
  step: 0.005
  lagrangian: trapezoidal
  force: trapezoidal
