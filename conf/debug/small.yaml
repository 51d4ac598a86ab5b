# @package _global_
# A small, fast configuration of the real pipeline (2 seeds, narrow networks, one peer), for tests
# and a quick look: python -m experiments.run +debug=small train.epochs=10
train:
  seeds: 2
model:
  hidden: 16
run:
  log_every: 5
  checkpoint_every: 5
  checkpoint_min_s: 0  # every 5 epochs however quick: the resume tests need mid-run checkpoints
peers: [dmdc]
