"""Open-loop predictions of a finished run:

    python -m experiments.predict run_dir=DIR input=IN.npz output=OUT.npz

`IN.npz` holds raw initial observations `y0 (N, n)` and inputs `u (N, K, m)`; `OUT.npz` gets
`y (S, N, K+1, n)` for the S seeds and `y_mean (N, K+1, n)` over the seeds that did not diverge,
in the same raw units as the input.
"""

import experiments  # noqa: F401  (host devices, before JAX starts)

import sys

from tcblran_jax import inference
from tcblran_jax.cli import refuse_bad_input


@refuse_bad_input
def main(argv: list[str]) -> None:
    inference.run(inference.parse_args(argv))


if __name__ == "__main__":
    main(sys.argv[1:])
