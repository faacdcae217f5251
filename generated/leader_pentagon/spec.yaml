name: leader_pentagon
dimension: 2
agents:
  - {mass: 1.0, prescribed: {path: ["4*cos(t/4)", "4*sin(t/4)"]}}
  - {mass: 1.0}
  - {mass: 1.0}
  - {mass: 1.0}
  - {mass: 1.0}
graph:
  edges:
    - [0, 1]
    - [1, 2]
    - [2, 3]
    - [3, 4]
    - [4, 0]
    - [0, 2]
    - [0, 3]
potential:
  type: distance
  distance: [3.0, 3.0, 3.0, 3.0, 3.0, 4.854101966249684, 4.854101966249684]
force:
  type: consensus
  gain: [2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0]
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
    - [4.0, 0.0]
    - [2.4, 2.3]
    - [-0.5, 1.6]
    - [-0.7, -1.4]
    - [2.1, -2.5]
  velocities:
    - [0.0, 1.0]
    - [0.0, 0.0]
    - [0.0, 0.0]
    - [0.0, 0.0]
    - [0.0, 0.0]
horizon: 50.0
