"""A finished run's model for another program:

    python -m experiments.export run_dir=DIR format=npz        # DIR/model.npz, read by NumPy alone
    python -m experiments.export run_dir=DIR format=jax                 # DIR/model.jax (jax.export)

`format=npz` holds the weights, `A`, `B`, the scaler and a JSON spec; `format=jax` a serialized
predict function, raw `y0 (N, n)` and `u (N, K, m)` (float32, any N and K unless `batch` or
`num_steps` fixes them) to `(S, N, K+1, n)` for the platforms given (`platforms=[cpu,cuda]`),
that a process with only `jax` installed calls (shapes in the `.json` beside it). Another
`output=PATH` than the default lies in no run folder; an existing file, the default's too, is
replaced only with `overwrite=true`.
"""

import experiments  # noqa: F401  (host devices, before JAX starts)

import dataclasses
import enum
import logging
import os
from typing import Optional

import hydra
from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, OmegaConf

from tcblran_jax import export, folder, loading
from tcblran_jax.cli import ToolRun, check_counts, one_line_config_errors, refuse_bad_input
from tcblran_jax.config import ConfigError


class Format(enum.StrEnum):
    npz = "npz"
    jax = "jax"


@dataclasses.dataclass
class ExportConfig:
    run_dir: str = MISSING  # a finished run's folder
    format: Format = Format.npz
    output: Optional[str] = None  # default: run_dir/model.npz or run_dir/model.jax (elsewhere: in no run folder)
    overwrite: bool = False  # replace an existing output
    num_steps: Optional[int] = None  # format=jax: a fixed prediction horizon K (default: any K, at call time)
    batch: Optional[int] = None  # format=jax: a fixed N (default: any N)
    platforms: Optional[list[str]] = None  # format=jax: where it may run, e.g. [cpu,cuda] (default: this backend)
    run: ToolRun = dataclasses.field(default_factory=ToolRun)  # run.debug=true: tracebacks


ConfigStore.instance().store(name="export_schema", node=ExportConfig)


def files(output: str, fmt: Format) -> tuple[str, ...]:
    """The files an export to `output` writes: `format=jax` adds its `.json` sidecar."""
    return (output, output + ".json") if fmt == Format.jax else (output,)


def write(cfg) -> str:
    """Export the run of `cfg.run_dir` as `cfg.format`; the path written."""
    if OmegaConf.is_missing(cfg, "run_dir"):
        raise ConfigError("missing argument run_dir=...")
    check_counts(cfg, ("num_steps",))
    default = os.path.join(cfg.run_dir, f"model.{cfg.format}")
    output = cfg.output or default
    for path, documented in zip(files(output, cfg.format), files(default, cfg.format)):
        folder.check_output(path, (os.path.join(cfg.run_dir, loading.RESULTS),), default=documented)
        folder.check_new(path, cfg.overwrite)
    model = loading.load_run(cfg.run_dir)
    if model.diverged_seeds:
        logging.getLogger("tcblran_jax").warning(
            "seeds %s diverged in training: the export keeps them, flagged in its diverged array (a loaded model's "
            "ensembles leave them out)", model.diverged_seeds)
    if cfg.format == Format.npz:
        export.export_npz(model, output)
    else:
        export.export_jax(model, output, num_steps=cfg.num_steps, batch=cfg.batch,
                          platforms=None if cfg.platforms is None else list(cfg.platforms))
    return output


@one_line_config_errors
@hydra.main(config_path=experiments.TOOLS_DIR, config_name="export", version_base="1.3")
@refuse_bad_input
def main(cfg) -> None:
    logging.getLogger("tcblran_jax").info("wrote %s", write(cfg))


if __name__ == "__main__":
    main()
