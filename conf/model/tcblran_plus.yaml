# tcBLRAN (Table I values) plus the two options that lowered the validation error in the ablation
# (python -m experiments.ablate compare={...}; README "Beyond the paper"): a latent stability
# penalty on ||A~ + B~ u||_2 over the input box, and the seed-median ensemble as the prediction.
name: tcblran_plus
gamma_tc: 2.0
gamma_stab: 1.0
stab_radius: 1.0
ensemble: median
