# The paper's triangle (distance-based shape control with velocity consensus, d = 10, w = 1)
# with small mismatches in the distances the agents measure (docs/math.md section 10): agent i
# of edge (i, j) steers to d + mu_ij, agent j to d + mu_ji. The shape settles, distorted, and
# the formation keeps moving rigidly (a steady translation and rotation).
name: mismatch_triangle
dimension: 2
agents: 3
graph:
  edges: [[0, 1], [1, 2], [0, 2]]
potential:
  type: distance
  distance: 10.0
  mismatch: {ij: [0.1, 0.0, 0.05], ji: [0.0, -0.05, 0.0]}
force:
  type: consensus
  gain: 1.0
discretization:
  step: 0.005
  lagrangian: trapezoidal
  force: trapezoidal
  start: legendre
initial:
  positions: [[5.03, -6.56], [2.02, 2.22], [-2.33, 12.28]]
  velocities: [[2.80, -2.90], [0.19, 2.07], [-0.67, 1.67]]
horizon: 40.0
