name: paper_triangle_yoshida6
dimension: 2
agents: 3
graph:
  edges:
    - [0, 1]
    - [1, 2]
    - [0, 2]
potential:
  type: distance
  distance: [10.0, 10.0, 10.0]
force:
  type: consensus
  gain: [1.0, 1.0, 1.0]
discretization:
  step: 0.005
  lagrangian: trapezoidal
  force: trapezoidal
  start: legendre
  composition: yoshida6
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
runtime: [h]
