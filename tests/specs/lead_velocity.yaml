# A leader with a constant velocity and two followers (docs/math.md section 11).
name: lead_velocity
dimension: 2
agents: [{mass: 1.0, prescribed: {velocity: [1.0, 0.5]}}, {mass: 1.0}, {mass: 2.0}]
graph: {edges: [[0, 1], [1, 2], [0, 2]]}
potential: {type: distance, distance: 10}
force: {type: consensus, gain: 1}
discretization: {step: 0.005, lagrangian: trapezoidal, force: trapezoidal}
