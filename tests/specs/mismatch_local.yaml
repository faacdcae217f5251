# Mismatched distances per edge end, no consensus force: explicit-local (section 10).
name: mismatch_local
dimension: 3
agents: 4
graph: {edges: [[0, 1], [1, 2], [2, 3], [3, 0], [0, 2], [1, 3]]}
potential: {type: distance, distance: 2.0, mismatch: {ij: [0.05, 0, 0, -0.03, 0, 0.02], ji: [0, 0, 0.04, 0, -0.01, 0]}}
force: {type: none}
discretization: {step: 0.01, lagrangian: trapezoidal, force: trapezoidal}
