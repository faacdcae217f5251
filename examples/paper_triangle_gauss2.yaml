# The paper's triangle (examples/paper_triangle.yaml) at order 4: a Galerkin discrete Lagrangian,
# a quadratic through three control points per step at two Gauss nodes (docs/math.md section 13),
# the forces at the same nodes. Each step is a Newton solve for the inner control point and
# q_{k+1} of every agent.
name: paper_triangle_gauss2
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
  lagrangian: {galerkin: gauss, degree: 2}
  start: legendre
initial:
  positions:  [[5.03, -6.56], [2.02, 2.22], [-2.33, 12.28]]
  velocities: [[2.80, -2.90], [0.19, 2.07], [-0.67, 1.67]]
horizon: 10.0
