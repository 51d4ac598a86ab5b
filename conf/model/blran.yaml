name: blran
gamma_tc: 0.0
