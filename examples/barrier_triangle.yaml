# The paper's triangle with a collision barrier added to the distance potential,
#   V_ij = (|r|^2 - d^2)^2 / 4 + k / |r|^2,   r = q_i - q_j,
# and a nonlinear (cubic) velocity consensus,
#   f_ij = -c (v_i - v_j) |v_i - v_j|^2   (agent j gets it with i and j swapped).
# Trapezoidal rules: p^- stays affine in q_{k+1} for the potential, but the cubic
# force makes it nonlinear in v_k = (q_{k+1} - q_k)/h, so the scheme is implicit.
name: barrier_triangle
dimension: 2
agents: 3
graph:
  edges: [[0, 1], [1, 2], [0, 2]]
potential:
  type: expression
  expr: "(dot(r, r) - d**2)**2/4 + k/dot(r, r)"
  parameters: {d: 10.0, k: 50.0}
force:
  type: expression
  expr: "-c*(v_i - v_j)*dot(v_i - v_j, v_i - v_j)"
  parameters: {c: 0.05}
discretization:
  step: 0.005
  lagrangian: trapezoidal
  force: trapezoidal
  start: legendre
initial:
  positions:  [[5.03, -6.56], [2.02, 2.22], [-2.33, 12.28]]
  velocities: [[2.80, -2.90], [0.19, 2.07], [-0.67, 1.67]]
horizon: 10.0
