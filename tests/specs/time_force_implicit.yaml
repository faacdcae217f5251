# A time-varying target distance as an edge force, under the midpoint rules (implicit).
name: time_force_implicit
dimension: 2
agents: 3
graph: {edges: [[0, 1], [1, 2], [0, 2]]}
potential: {type: distance, distance: 2}
force: {type: expression, expr: "-(v_i - v_j) + a*sin(t)*r", parameters: {a: 0.3}}
discretization: {step: 0.01, lagrangian: midpoint, force: midpoint}
