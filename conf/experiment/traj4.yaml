# @package _global_
# Four training trajectories: the paper's and three from random states in the box of its training states.
# python -m experiments.run +experiment=traj4   (the run records experiment: traj4)
experiment: traj4
data:
  train_trajectories: 4
