name: duffing
n_train: 32
