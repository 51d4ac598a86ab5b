name: pendulum
n_train: 32
