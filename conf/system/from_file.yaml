# A user's trajectory file: python -m experiments.run system=from_file data.path=FILE.npz
name: from_file
n_train: null  # the whole file
