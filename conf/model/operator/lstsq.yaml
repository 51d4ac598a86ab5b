# A~, B~_i by ridge least squares on each batch's encoded transitions, differentiable, the lift trained
# through the fit (model/operator=lstsq); refit once on all the training data after training.
_target_: tcblran_jax.pieces.LeastSquaresOperator
ridge: 1.0e-6
form: bilinear  # or linear: EDMDc's form, the input through the constant coordinate (needs one)
refit: true
