# The paper's triangle (examples/paper_triangle.yaml) with control inputs: a force u_i per
# agent held constant on each step (docs/math.md section 9.2), for the optimal-control
# example examples/optimal_control.py. The step is coarser than the paper's h = 0.005: an
# optimal-control transcription has one set of unknowns per step, and h = 0.02 keeps the
# explicit scheme well inside its stability limit on the paper's initial transient
# (h * omega ~ 1 at the largest edge stretch).
name: paper_triangle_control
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
  step: 0.02
  lagrangian: trapezoidal
  force: trapezoidal
  start: legendre
initial:
  positions:  [[5.03, -6.56], [2.02, 2.22], [-2.33, 12.28]]
  velocities: [[2.80, -2.90], [0.19, 2.07], [-0.67, 1.67]]
horizon: 6.0
control: {type: force}
