name: barrier_triangle
dimension: 2
agents: 3
graph:
  edges:
    - [0, 1]
    - [1, 2]
    - [0, 2]
potential:
  type: expression
  expr: "(dot(r, r) - d**2)**2/4 + k/dot(r, r)"
  parameters:
    d: [10.0, 10.0, 10.0]
    k: [50.0, 50.0, 50.0]
force:
  type: expression
  expr: "-c*(v_i - v_j)*dot(v_i - v_j, v_i - v_j)"
  parameters:
    c: [0.05, 0.05, 0.05]
discretization:
  step: 0.005
  lagrangian: trapezoidal
  force: trapezoidal
  start: legendre
  newton:
    tolerance: 1e-12
    max_iterations: 50
  allow_inconsistent: false
  energy: discrete
initial:
  positions:
    - [5.03, -6.56]
    - [2.02, 2.22]
    - [-2.33, 12.28]
  velocities:
    - [2.8, -2.9]
    - [0.19, 2.07]
    - [-0.67, 1.67]
horizon: 10.0
