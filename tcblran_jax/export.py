"""A learned model outside this package: an `.npz` of plain arrays, or a serialized `jax.export` predict.

`export_npz` writes every weight under its path with the seed axis first, the scaler, the
divergence flags and a JSON `spec` saying how to run them (readable by NumPy alone, no pickle;
`export.load_model` reads it back). `export_jax` writes the per-seed raw predict function, which
a process with only `jax` installed calls:

    exported = jax.export.deserialize(bytearray(open(path, "rb").read()))
    y = exported.call(y0, u)  # float32 y0 (N, n), u (N, K, m) -> (S, N, K+1, n), any N and K
"""

from __future__ import annotations

import dataclasses
import io
import json

import jax
import jax.numpy as jnp
import numpy as np

from tcblran_jax import atomic
from tcblran_jax import model as model_lib
from tcblran_jax.config import ConfigError
from tcblran_jax.data import DataError, Scaler
from tcblran_jax.files import read_npz
from tcblran_jax.learned import FORMAT, LearnedModel
from tcblran_jax.loading import abstract_params, check_spec, checked_reencode, from_parts, path_name


def export_npz(model: LearnedModel, path: str) -> None:
    """Write `model` to `path` (written as named, atomically) in the layout of `export.npz_arrays`."""
    buffer = io.BytesIO()
    np.savez(buffer, **npz_arrays(model))
    atomic.write_bytes_atomic(path, buffer.getvalue())


def _dims(shape) -> list:
    return [str(d) if jax.export.is_symbolic_dim(d) else int(d) for d in shape]


def export_jax(model: LearnedModel, path: str, *, num_steps: int | None = None, batch: int | None = None,
               platforms=None) -> jax.export.Exported:
    """Serialize `model.predict` for float32 `y0 (N, n)`, `u (N, K, m)` to `path`, with the weights
    as constants. N and K are symbolic, chosen at call time, unless `batch` or `num_steps` fixes
    them. `platforms` (default: this backend; e.g. `["cpu", "cuda"]`) as in `jax.export.export`.
    Shapes and dtypes go to the sidecar `path + ".json"`."""
    for name, value in (("num_steps", num_steps), ("batch", batch)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
            raise ConfigError(f"{name}={value!r} must be a positive integer or None (symbolic: any, at call time)")
    n_symbolic, k_symbolic = jax.export.symbolic_shape("N, K")
    n_batch = n_symbolic if batch is None else batch
    steps = k_symbolic if num_steps is None else num_steps
    y0 = jax.ShapeDtypeStruct((n_batch, model.obs_dim), jnp.float32)
    u = jax.ShapeDtypeStruct((n_batch, steps, model.input_dim), jnp.float32)
    exported = jax.export.export(jax.jit(model.predict), platforms=platforms)(y0, u)
    atomic.write_bytes_atomic(path, exported.serialize())
    out = exported.out_avals[0]
    atomic.write_json_atomic(path + ".json", {
        "inputs": {"y0": _dims(y0.shape), "u": _dims(u.shape)}, "input_dtype": "float32",
        "output": _dims(out.shape), "output_dtype": str(out.dtype), "platforms": list(exported.platforms),
        "num_seeds": model.num_seeds, "diverged": list(model.diverged), "system": model.system,
        "call": "jax.export.deserialize(bytearray(open(path, 'rb').read())).call(y0, u)",
    })
    return exported


# ---------------------------------------------------------------- reading an npz export


def spec_record(model: LearnedModel) -> dict:
    """What the `spec` entry of an export says: the spec's fields and how to run the arrays."""
    spec = model.spec
    paths = [path_name(p) for p, _ in jax.tree_util.tree_flatten_with_path(model.params)[0]]
    layers = lambda net: sorted({p.rsplit("/", 1)[0] for p in paths if p.startswith(net + "/")})  # noqa: E731
    return model_lib.spec_record(spec) | {
        "format": FORMAT, "version": 1, "activation": "tanh",
        "layers": {"encoder": layers("encoder"), "decoder": layers("decoder")},
        "dense": "x @ kernel + bias, tanh after every layer but the last (MLPLift, MLPReadout, DictionaryLift's net)",
        "pieces": "lift, readout, operator: tcblran_jax.pieces (docs/extending.md); DictionaryLift: "
                  "[1, monomials of y @ dictionary/weight + dictionary/bias, net(y)]; LinearReadout: z @ C + c",
        "step": "euler: z+ = (A + sum_i u_i B[i]) z; expm: z+ = expm(dt (A + sum_i u_i B[i])) z",
        "scaling": "encoder input 2 (y - scaler_low) / scaler_span - 1; output (y + 1) scaler_span / 2 + scaler_low",
        "seed_axis": "every weight, A and B has the seed axis first",
        "num_seeds": model.num_seeds, "system": model.system, "reencode_every": model.reencode_every,
    }


def npz_arrays(model: LearnedModel) -> dict[str, np.ndarray]:
    """The export's arrays: each weight by its path (`encoder/dense0/kernel`, ..., `A`, `B`), the
    scaler, the divergence flags, and `spec` and `config` as JSON strings (0-d unicode arrays)."""
    flat = {path_name(p): np.asarray(x) for p, x in jax.tree_util.tree_flatten_with_path(model.params)[0]}
    return flat | {"scaler_low": np.asarray(model.low, np.float64), "scaler_span": np.asarray(model.span, np.float64),
                   "diverged": np.asarray(model.diverged, bool), "spec": np.asarray(json.dumps(spec_record(model))),
                   "config": np.asarray(model.config_json)}


def _json_entry(arrays: dict, name: str, label: str) -> dict:
    if name not in arrays or arrays[name].dtype.kind != "U" or arrays[name].ndim != 0:
        raise DataError(f"{label}: no {name!r} JSON string; is it a tcblran model export?")
    try:
        value = json.loads(str(arrays[name][()]))
    except ValueError:
        raise DataError(f"{label}: its {name!r} entry is not valid JSON") from None
    if not isinstance(value, dict):
        raise DataError(f"{label}: its {name!r} entry is a JSON {type(value).__name__}, not an object")
    return value


def _spec_of(record: dict, label: str) -> model_lib.ModelSpec:
    if record.get("format") != FORMAT:
        raise DataError(f"{label}: not a tcblran model export (spec format {record.get('format')!r})")
    try:
        return model_lib.spec_from_record(record)  # only this package's pieces: an export is data
    except KeyError as err:
        raise DataError(f"{label}: its spec is incomplete (no {err})") from None
    except (TypeError, ValueError) as err:  # ModelSpec (or a piece) names the field
        raise DataError(f"{label}: its spec is invalid ({err})") from None


def from_arrays(arrays: dict, label: str = "model") -> LearnedModel:
    """The model that `npz_arrays` wrote; a missing, extra, misshapen or non-finite array, or a spec
    beyond `limits`, is a `DataError` (the sizes are checked before anything is built)."""
    record = _json_entry(arrays, "spec", label)
    spec, num_seeds = _spec_of(record, label), record.get("num_seeds")
    check_spec(spec, num_seeds, label)
    reencode_every = checked_reencode(record.get("reencode_every"), f"{label}: spec reencode_every")
    like = abstract_params(spec, num_seeds)
    names = [path_name(p) for p, _ in jax.tree_util.tree_flatten_with_path(like)[0]]
    fixed = ["scaler_low", "scaler_span", "diverged", "spec", "config"]
    missing, extra = [k for k in names + fixed[:4] if k not in arrays], sorted(set(arrays) - set(names) - set(fixed))
    if missing or extra:
        raise DataError(f"{label}: missing array(s) {missing}, unknown array(s) {extra}")
    params = jax.tree_util.tree_unflatten(jax.tree.structure(like), [arrays[k] for k in names])
    config = _json_entry(arrays, "config", label) if "config" in arrays else {}
    scaler = Scaler(arrays["scaler_low"], arrays["scaler_span"])
    model = from_parts(spec, params, scaler, arrays["diverged"], system=record.get("system", ""), config=config,
                       label=label)
    return dataclasses.replace(model, reencode_every=reencode_every)


def load_model(path: str) -> LearnedModel:
    """A model from an `.npz` export (`export.export_npz`); a missing or unreadable file is a `DataError`."""
    return from_arrays(read_npz(path, "model"), f"model={path!r}")
