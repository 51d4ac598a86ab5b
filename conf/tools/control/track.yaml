# Follow the true system's response to a hidden admissible input from the same initial state
# (the test trajectories): feasible by construction. Scored by the paper's relative error.
task: track
