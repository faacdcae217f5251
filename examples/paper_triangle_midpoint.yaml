# The paper's triangle (docs/math.md section 1) with the midpoint rule for both the
# Lagrangian and the forces: the potential is evaluated at (q_k + q_{k+1})/2, so the
# scheme is implicit (Newton with the exact Jacobian), symmetric, second order.
name: paper_triangle_midpoint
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
  lagrangian: midpoint
  force: midpoint
  start: legendre
  newton: {tolerance: 1.0e-12, max_iterations: 50}
initial:
  positions:  [[5.03, -6.56], [2.02, 2.22], [-2.33, 12.28]]
  velocities: [[2.80, -2.90], [0.19, 2.07], [-0.67, 1.67]]
horizon: 10.0
