"""Episodes of user trajectory files, and the dataset they give.

A file holds one trajectory `y (T, n)`, `u (T-1, m)`; or E episodes stacked, `y (E, T, n)`,
`u (E, T-1, m)`; or numbered episodes of any lengths, `y_0, u_0, y_1, u_1, ...`. The sampling step
is `dt`, or a uniform time vector (`t (T,)`, `t (E, T)` or `t_i`). `data.path` may also be a folder
of such files, their episodes taken in sorted file-name order. Episode 0 is the first training
trajectory, the others the extra ones: no window crosses two episodes.
"""

from __future__ import annotations

import itertools
import os
from typing import NamedTuple

import jax
import numpy as np

from tcblran_jax import limits
from tcblran_jax.data import DataError, Dataset, Scaler, gaussian_noise, noise_variance
from tcblran_jax.files import (INDEXED, OPTIONAL, as_float, check_pair, check_plain_names, check_test, common_step,
                               dt_scalar, finite_episodes, npz_files, numeric, read_npz, time_step, validate_trajectory)


class Episodes(NamedTuple):
    """Validated episodes: `ys[i] (T_i, n)`, `us[i] (T_i - 1, m)`, `names[i]` how messages name
    episode i, the sampling step `dt` (None where no time was required nor given) and the test
    arrays (`{}` when absent)."""

    ys: tuple
    us: tuple
    names: tuple
    dt: float | None
    test: dict


def _stacked_step(arrays: dict, e: int, t_len: int) -> float | None:
    if "dt" in arrays:
        return dt_scalar(arrays["dt"])
    if "t" not in arrays:
        return None
    t = as_float("t", arrays["t"])
    if t.ndim == 1:
        return time_step("t", t, t_len)
    if t.shape[:1] != (e,) or t.ndim != 2:
        raise DataError(f"t: shape {t.shape}, expected ({t_len},) or ({e}, {t_len})")
    return common_step([(f"t: episode {i}", time_step(f"t: episode {i}", t[i], t_len)) for i in range(e)])


def _stacked(arrays: dict, min_samples: int, need_time: bool) -> Episodes:
    """`y (E, T, n)`, `u (E, T-1, m)`, `dt` or `t (T,)` / `t (E, T)`, optional test arrays."""
    check_plain_names(arrays, need_time)
    y, u = as_float("y", arrays["y"]), as_float("u", arrays["u"])
    e, t_len, n = y.shape
    if e < 1:
        raise DataError(f"y: no episodes (shape {y.shape})")
    if u.shape[0] != e:
        raise DataError(f"u: {u.shape[0]} episodes, y has {e}")
    if n < 1 or u.shape[2] < 1:
        raise DataError(f"y and u need at least one channel, got y {y.shape}, u {u.shape}")
    if t_len < min_samples:
        raise DataError(f"y: {t_len} samples per episode, the training window needs at least {min_samples}")
    if u.shape[1] != t_len - 1:
        raise DataError(f"u: length {u.shape[1]} per episode must be len(y) - 1 = {t_len - 1}")
    finite_episodes("y", y)
    finite_episodes("u", u)
    dt = _stacked_step(arrays, e, t_len)
    return Episodes(tuple(y), tuple(u), tuple(f"y (episode {i})" for i in range(e)), dt,
                    check_test(arrays, n, u.shape[2]))


def _numbering(arrays: dict, need_time: bool) -> int:
    """The count E of numbered episodes `y_0 ... y_{E-1}`, each with its `u_i` (and `t_i`, all or none)."""
    idx = {"y": set(), "u": set(), "t": set()}
    for k in arrays:
        if match := INDEXED.fullmatch(k):
            idx[match[1]].add(int(match[2]))
    plain = sorted(set(arrays) & {"y", "u", "t"})
    if plain:
        first = f"{plain[0]}_0" if f"{plain[0]}_0" in arrays else min(k for k in arrays if INDEXED.fullmatch(k))
        raise DataError(f"{plain[0]} and {first}: a file holds y, u (one trajectory or stacked episodes) "
                        f"or numbered episodes y_0, u_0, y_1, ..., not both")
    unknown = sorted(k for k in arrays if not INDEXED.fullmatch(k) and k not in ("dt", *OPTIONAL))
    if unknown:
        raise DataError(f"unknown array(s) {unknown}; numbered episodes allow y_i, u_i, t_i, dt and {list(OPTIONAL)}")
    ys = idx["y"]
    e = next(i for i in itertools.count() if i not in ys)
    if e < len(ys) or e == 0:
        raise DataError(f"y_{e}: missing: the numbered episodes must run y_0, y_1, ... without a gap")
    for kind, what in (("u", "its inputs"), ("t", "its time vector")):
        odd = sorted(idx[kind] ^ ys) if kind == "u" or idx["t"] else []
        if odd:
            i = odd[0]
            raise DataError(f"{kind}_{i}: missing (y_{i} needs {what})" if i in ys
                            else f"{kind}_{i}: there is no y_{i}")
    if idx["t"] and "dt" in arrays:
        raise DataError("dt and t_0: give the sampling step dt or the time vectors t_i, not both")
    if need_time and not idx["t"] and "dt" not in arrays:
        raise DataError("missing array(s) ['dt']; numbered episodes need dt or a time vector t_i for each")
    return e


def _ragged(arrays: dict, min_samples: int, need_time: bool) -> Episodes:
    """`y_i (T_i, n)`, `u_i (T_i - 1, m)` for i = 0 ... E-1, `dt` or every `t_i (T_i,)`, optional test arrays."""
    e = _numbering(arrays, need_time)
    ys, us = [], []
    for i in range(e):
        y, u = numeric(f"y_{i}", arrays[f"y_{i}"]), numeric(f"u_{i}", arrays[f"u_{i}"])
        check_pair(y, u, f"y_{i}", f"u_{i}", min_samples)
        for name, a, b in ((f"y_0 and y_{i}", y, ys[:1]), (f"u_0 and u_{i}", u, us[:1])):
            if b and a.shape[1] != b[0].shape[1]:
                raise DataError(f"{name} have different channel counts ({b[0].shape[1]} and {a.shape[1]})")
        ys.append(y)
        us.append(u)
    if "dt" in arrays:
        dt = dt_scalar(arrays["dt"])
    else:
        dt = common_step([(f"t_{i}", time_step(f"t_{i}", arrays[f"t_{i}"], len(ys[i])))
                          for i in range(e) if f"t_{i}" in arrays])
    return Episodes(tuple(ys), tuple(us), tuple(f"y_{i}" for i in range(e)), dt,
                    check_test(arrays, ys[0].shape[1], us[0].shape[1]))


def parse_episodes(arrays: dict, *, min_samples: int = 2, need_time: bool = True) -> Episodes:
    """The episodes of one file's arrays, in whichever of the three forms they come."""
    if any(INDEXED.fullmatch(k) for k in arrays):
        return _ragged(arrays, min_samples, need_time)
    if np.ndim(arrays.get("y")) == 3 and np.ndim(arrays.get("u")) == 3:
        return _stacked(arrays, min_samples, need_time)
    out = validate_trajectory(arrays, min_samples=min_samples, need_time=need_time)
    return Episodes((out["y"],), (out["u"],), ("y",), out.get("dt"), {k: out[k] for k in OPTIONAL if k in out})


def _file_episodes(path: str, name: str, label: str, min_samples: int, need_time: bool) -> Episodes:
    """One file of a folder, every message prefixed with its file `name`."""
    try:
        ep = parse_episodes(read_npz(path, label), min_samples=min_samples, need_time=need_time)
    except DataError as err:
        raise DataError(f"{name}: {err}") from None
    return ep._replace(names=tuple(f"{name}: {n}" for n in ep.names))


def _input_name(name: str) -> str:
    """The inputs' name of an episode named `name` ("a.npz: y_1" -> "a.npz: u_1")."""
    prefix, sep, local = name.rpartition(": ")
    return f"{prefix}{sep}u{local[1:]}"


def _joined(parts: list[Episodes], files: list[str]) -> Episodes:
    """The episodes of a folder's files, one after another: one channel count, one dt, one test set."""
    first = parts[0]
    for p in parts[1:]:
        for a, b, names in ((first.ys[0], p.ys[0], (first.names[0], p.names[0])),
                            (first.us[0], p.us[0], (_input_name(first.names[0]), _input_name(p.names[0])))):
            if a.shape[1] != b.shape[1]:
                raise DataError(f"{names[0]} and {names[1]} have different channel counts "
                                f"({a.shape[1]} and {b.shape[1]})")
    dt = common_step([(f"{f}: dt", p.dt) for f, p in zip(files, parts)])
    tested = [f for f, p in zip(files, parts) if p.test]
    if len(tested) > 1:
        raise DataError(f"{tested[1]}: test arrays: {tested[0]} has them already; a folder holds one test set")
    test = next((p.test for p in parts if p.test), {})
    return Episodes(*(tuple(x for p in parts for x in getattr(p, f)) for f in ("ys", "us", "names")), dt, test)


def load_episodes(path: str, *, min_samples: int = 2, label: str = "data.path", need_time: bool = True) -> Episodes:
    """The validated episodes of an `.npz` file or of a folder of them (sorted by file name)."""
    if not path:
        raise DataError(f"{label} is empty: system=from_file needs {label}=FILE.npz (or a folder of them)")
    if not os.path.isdir(path):
        return parse_episodes(read_npz(path, label), min_samples=min_samples, need_time=need_time)
    files = npz_files(path)
    if not files:
        raise DataError(f"{label}={path!r}: a folder without .npz files")
    parts = [_file_episodes(os.path.join(path, f), f, label, min_samples, need_time) for f in files]
    return _joined(parts, files)


def rollout_inputs(ep: Episodes) -> tuple[np.ndarray, np.ndarray]:
    """`y0 (E, n)`, `u (E, T-1, m)`: each episode predicted from its first sample under its inputs.

    Episodes of different lengths are refused (one prediction array holds one length).
    """
    for name, y in zip(ep.names[1:], ep.ys[1:]):
        if y.shape[0] != ep.ys[0].shape[0]:
            raise DataError(f"input: predict needs episodes of one length: {ep.names[0]} has {ep.ys[0].shape[0]} "
                            f"samples, {name} has {y.shape[0]} (put each length in its own file)")
    return np.stack([y[0] for y in ep.ys]), np.stack(ep.us)


def noisy_episodes(key: jax.Array, ys, snr_db: float | None) -> tuple[list[np.ndarray], float]:
    """Every episode plus i.i.d. Gaussian noise of ONE variance, `noise_variance` over all of them
    (the same sensor); episode 0 draws with `key` (one episode: exactly `add_noise`), episode i with
    `fold_in(key, i)`. Returns the noisy episodes and the variance (0 when clean)."""
    if snr_db is None:
        return [np.array(y, dtype=np.float64) for y in ys], 0.0
    variance = noise_variance(np.concatenate(ys), snr_db)
    keys = [key, *(jax.random.fold_in(key, i) for i in range(1, len(ys)))]
    return [y + gaussian_noise(k, y.shape, variance) for k, y in zip(keys, ys)], variance


def _first_samples(y, u, n_train: int | None, name: str):
    n = y.shape[0] if n_train is None else n_train
    if not 2 <= n <= y.shape[0]:
        raise DataError(f"{name}: {y.shape[0]} samples, fewer than the training window n_train={n}")
    return y[:n], u[: n - 1]


def held_out_segments(y, u, eval_steps: int, name: str) -> tuple[np.ndarray, np.ndarray]:
    """The validation split's evaluation set from the held-out episode: consecutive, non-overlapping
    segments of `eval_steps` samples (segment j: samples j*S ... j*S + S - 1, S = eval_steps, and
    the S - 1 inputs between them), each predicted from its first sample; a tail shorter than S is
    left out. The episode is used clean (no noise is added) and whole (`n_train` does not cut it)."""
    count = y.shape[0] // eval_steps
    if count == 0:
        raise DataError(f"{name}: {y.shape[0]} samples, fewer than data.eval_steps={eval_steps}: "
                        f"the held-out episode gives no evaluation segment")
    starts = eval_steps * np.arange(count)
    return (np.stack([y[s : s + eval_steps] for s in starts]), np.stack([u[s : s + eval_steps - 1] for s in starts]))


def _evaluation_set(ep: Episodes, split: str, eval_steps: int, path: str):
    """`(training episodes, eval_y, eval_u)` of a split: the file's test arrays for `test`; for
    `validation` the last episode, held out (see `held_out_segments`)."""
    if split == "test":
        return ep, ep.test.get("test_y"), ep.test.get("test_u")
    if split != "validation":
        raise DataError(f"split must be 'test' or 'validation', got {split!r}")
    if len(ep.ys) < 2:
        raise DataError(f"data.split=validation holds out the last episode, and data.path={path!r} holds one: "
                        f"give 2 or more episodes, or data.split=test")
    eval_y, eval_u = held_out_segments(ep.ys[-1], ep.us[-1], eval_steps, ep.names[-1])
    return ep._replace(ys=ep.ys[:-1], us=ep.us[:-1], names=ep.names[:-1]), eval_y, eval_u


def _check_data_memory(train: list) -> None:
    """Refuse training episodes that cannot fit the memory budget: a file's channels and length are
    known only once it is read."""
    samples, (n, m) = sum(y.shape[0] for y, _ in train), (train[0][0].shape[1], train[0][1].shape[1])
    part = limits.Part(f"the training data ({samples} samples of data.path x {n + m} channels)",
                       limits.series_bytes(samples, n, m), "lower system.n_train or use fewer episodes")
    limits.check_memory([part], "this run", DataError)


def file_dataset(
    path: str,
    *,
    key: jax.Array,
    n_train: int | None,
    snr_db: float | None,
    per_channel_scaling: bool = False,
    min_samples: int = 2,
    split: str = "test",
    eval_steps: int = 250,
    stop: bool = False,
) -> Dataset:
    """A dataset from a user's trajectory file or folder; observations are the states (identity basis).

    Every training episode is one training trajectory (episode 0 `y_train`, the rest `extra_train`:
    no window crosses two), cut to its first `n_train` samples (None: all); noise as in
    `noisy_episodes`; the scaler is fit on every training episode. The split: see `_evaluation_set`.
    `stop` holds the last training episode out, for early stopping (`stop_train`).
    """
    full = load_episodes(path, min_samples=min_samples)
    ep, eval_y, eval_u = _evaluation_set(full, split, eval_steps, path)
    noisy, variance = noisy_episodes(key, ep.ys, snr_db)
    train = [_first_samples(y, u, n_train, name) for y, u, name in zip(noisy, ep.us, ep.names)]
    held = []
    if stop:  # early stopping holds out the last training episode
        if len(train) < 2:
            raise DataError(f"train.early_stopping=true holds out the last training episode, and data.path={path!r} "
                            f"gives {len(train)}: give 2 or more training episodes, or train.early_stopping=false")
        train, held = train[:-1], train[-1:]
    _check_data_memory(train)
    info = {"system": "from_file", "path": os.path.abspath(path), "snr_db": snr_db, "split": str(split),
            "episodes": len(train), "noise_variance": variance}
    if split == "validation":
        info["held_out"] = full.names[-1]
    if stop:
        info["stop_episode"] = ep.names[-1]
    return Dataset(
        y_train=train[0][0],
        u_train=train[0][1],
        scaler=Scaler.fit(np.concatenate([y for y, _ in train]), per_channel_scaling),
        state_basis=np.eye(train[0][0].shape[1]),
        dt=ep.dt,
        eval_y=eval_y,
        eval_u=eval_u,
        info=info,
        extra_train=tuple(train[1:]),
        stop_train=tuple(held),
    )
