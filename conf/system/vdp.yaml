name: vdp
n_train: 256
