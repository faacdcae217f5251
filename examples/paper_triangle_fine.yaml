# The paper's example: three agents in the plane forming an equilateral triangle of
# side 10 with velocity consensus (docs/math.md section 1), h = 0.00005 (the paper's Figure 3).
name: paper_triangle_fine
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
  step: 0.00005
  lagrangian: trapezoidal
  force: trapezoidal
  start: legendre
initial:
  positions:  [[5.03, -6.56], [2.02, 2.22], [-2.33, 12.28]]
  velocities: [[2.80, -2.90], [0.19, 2.07], [-0.67, 1.67]]
horizon: 10.0
