# tcBLRAN trained as in the paper, predicting with the seed-median ensemble: the one option that
# lowered the validation median in the ablation (python -m experiments.ablate; README "Beyond the paper").
name: tcblran_plus
gamma_tc: 2.0
ensemble: median
