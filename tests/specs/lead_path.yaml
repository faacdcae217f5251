# A leader on a circle, four followers on a pentagon, a gust in time on agent 1 (sections 10, 11).
name: lead_path
dimension: 2
agents:
  - {mass: 1.0, prescribed: {path: ["4*cos(t/2)", "4*sin(t/2)"]}}
  - {mass: 1.0}
  - {mass: 1.0}
  - {mass: 1.5}
  - {mass: 1.0}
graph: {edges: [[0, 1], [1, 2], [2, 3], [3, 4], [4, 0], [0, 2], [0, 3]]}
potential: {type: distance, distance: [3.0, 3.0, 3.0, 3.0, 3.0, 4.854, 4.854]}
force: {type: consensus, gain: 1.5}
agent_force: {type: expression, expr: "g*sin(3*t)*q/(1 + norm(q))", parameters: {g: [0.0, 0.2, 0.0, 0.0, 0.0]}}
discretization: {step: 0.01, lagrangian: trapezoidal, force: trapezoidal}
