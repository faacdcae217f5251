# The expression example of the README: barrier, cubic consensus, drag, gravity, a 3/8 rule.
name: readme_expr
dimension: 2
agents: 3
graph:
  edges: [[0, 1], [1, 2], [0, 2]]
potential:
  type: expression
  expr: "(dot(r, r) - d**2)**2/4 + k/dot(r, r)"
  parameters: {d: 10.0, k: 50.0}
force:
  type: expression
  expr: "-c*(v_i - v_j)*dot(v_i - v_j, v_i - v_j)"
  parameters: {c: 0.05}
agent_force:
  type: expression
  expr: "-b*v"
  parameters: {b: [0.1, 0.2, 0.3]}
lagrangian:
  type: expression
  expr: "m*dot(v, v)/2 - m*g*q[1]"
  parameters: {g: 9.81}
discretization:
  step: 0.005
  lagrangian: {nodes: [0, "1/3", "2/3", 1], weights: ["1/8", "3/8", "3/8", "1/8"]}
  force: trapezoidal
initial:
  positions:  [[5.03, -6.56], [2.02, 2.22], [-2.33, 12.28]]
  velocities: [[2.80, -2.90], [0.19, 2.07], [-0.67, 1.67]]
