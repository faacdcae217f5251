name: rigid_formation
dimension: 3
agents:
  - {mass: 1.0, inertia: [1.0, 1.0, 1.8]}
  - {mass: 1.2, inertia: [1.2, 1.1, 2.0]}
  - {mass: 0.9, inertia: [0.9, 1.0, 1.7]}
  - {mass: 1.1, inertia: [1.1, 1.3, 2.2]}
graph:
  edges:
    - [0, 1]
    - [1, 2]
    - [2, 3]
    - [3, 0]
    - [0, 2]
potential:
  type: distance
  distance: [2.0, 2.0, 2.0, 2.0, 2.8284271247461903]
force:
  type: consensus
  gain: [0.8, 0.8, 0.8, 0.8, 0.8]
attitude:
  potential:
    type: alignment
    gain: [1.0, 1.0, 1.0, 1.0, 1.0]
  force:
    type: damping
    gain: [2.0, 2.0, 2.0, 2.0]
discretization:
  step: 0.01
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
    - [0.0, 0.0, 1.0]
    - [2.4, 0.3, 1.0]
    - [2.2, 1.7, 1.0]
    - [-0.3, 2.3, 1.0]
  velocities:
    - [0.3, -0.2, 0.1]
    - [-0.1, 0.4, 0.1]
    - [0.2, 0.1, 0.1]
    - [-0.4, -0.3, 0.1]
  attitudes:
    - [0.830338757400545, 0.344934390360551, -0.43193125602343, 0.07066260945604]
    - [0.92871304861619, -0.080643731351281, -0.038410663627122, -0.359879539351002]
    - [0.848119770220008, -0.133207315592468, 0.511605588802579, 0.034761874813885]
    - [0.712224880496921, -0.154241349497134, -0.366317024158655, -0.578582028339974]
  angular_velocities:
    - [0.4, -0.3, 0.8]
    - [-0.2, 0.5, -0.6]
    - [0.3, 0.2, 0.5]
    - [-0.5, -0.4, 0.3]
horizon: 20.0
