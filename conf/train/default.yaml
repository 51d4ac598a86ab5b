seeds: 10
epochs: 600
lr: 0.01
lr_decay: 0.5
decay_epochs: [30, 100, 200, 400]
grad_clip: 0.05
