# A 3-D tetrahedron started with agent 2 on the line through agents 0 and 1 (vigen estimate: a degenerate placement).
name: tetra_collinear
dimension: 3
agents: 4
graph:
  edges: [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]
potential:
  type: distance
  target: [[0, 0, 0], [4, 0, 0], [2, 3.4641016151377544, 0], [2, 1.1547005383792515, 3.265986323710904]]
force:
  type: consensus
  gain: 0.7
discretization:
  step: 0.01
  lagrangian: trapezoidal
  force: trapezoidal
initial:
  positions: [[0, 0, 0], [4, 0, 0], [8, 0, 0], [2.4, 0.8, 3.7]]
  velocities: [[0.5, 0.1, -0.2], [-0.3, 0.4, 0.2], [0.1, -0.6, 0.3], [0.2, 0.3, -0.4]]
horizon: 5.0
