name: tcblran
gamma_tc: 2.0
