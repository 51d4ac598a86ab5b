"""The paper's grid, in table order: the one place the studies, the benchmark and the CLIs read it from."""

SYSTEMS = ("pendulum", "vdp", "duffing")
NOISES = ("clean", "20db")
MODELS = ("blran", "tcblran", "tcblran_plus")  # table order
PAPER_MODELS = ("blran", "tcblran")  # what `experiments.reproduce` runs by default
