# A controlled explicit triangle with every built-in parameter at run time.
name: control_runtime
dimension: 2
agents: 3
graph: {edges: [[0, 1], [1, 2], [0, 2]]}
potential: {type: distance, distance: 1.0}
force: {type: consensus, gain: 1.0}
discretization: {lagrangian: trapezoidal, force: midpoint, step: 0.01}
initial: {positions: [[0,0],[1,0.1],[0.4,0.9]], velocities: [[0,0],[0,0],[0,0]]}
control: {type: force}
runtime: [h, m, d, w]
