# @package _global_
# Two training trajectories: the paper's and one from a random state in the box of its training states.
# python -m experiments.run +experiment=traj2   (the run records experiment: traj2)
experiment: traj2
data:
  train_trajectories: 2
