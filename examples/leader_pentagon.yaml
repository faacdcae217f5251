# Five agents keep a regular pentagon (side 3, diagonals from the leader 4.854) while agent 0,
# the leader, follows a prescribed circle of radius 4 at speed 1 (docs/math.md section 11). The
# followers start on the pentagon, at rest, slightly perturbed.
name: leader_pentagon
dimension: 2
agents:
  - {mass: 1.0, prescribed: {path: ["4*cos(t/4)", "4*sin(t/4)"]}}
  - {mass: 1.0}
  - {mass: 1.0}
  - {mass: 1.0}
  - {mass: 1.0}
graph:
  edges: [[0, 1], [1, 2], [2, 3], [3, 4], [4, 0], [0, 2], [0, 3]]
potential:
  type: distance
  distance: [3.0, 3.0, 3.0, 3.0, 3.0, 4.854101966249684, 4.854101966249684]
force:
  type: consensus
  gain: 2.0
discretization:
  step: 0.005
  lagrangian: trapezoidal
  force: trapezoidal
  start: legendre
initial:
  positions: [[4.0, 0.0], [2.4, 2.3], [-0.5, 1.6], [-0.7, -1.4], [2.1, -2.5]]
  velocities: [[0.0, 1.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]
horizon: 50.0
