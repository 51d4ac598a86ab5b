"""Peak memory of a many-seed program, measured in a fresh process so that the peak is its own."""

from __future__ import annotations

from tcblran_bench.chunk import call_chunk, compile_chunk, init_host, place
from tcblran_bench.instruments import in_fresh_process, reset_peak_rss, rss_mb, status_mb
from tcblran_bench.settings import REPO, SETTINGS, compose, prepare


def memory_probe(name: str, num_seeds: int, num_epochs: int | None, overrides) -> dict:
    """Peak RSS of this process over compiling and running two chunks of `num_seeds` seeds.

    Reported for the whole process and from after the data build (the kernel's high-water mark reset).
    """
    setting, _ = prepare(name, compose([*SETTINGS[name], *overrides]))
    after_data, data_peak = status_mb("VmRSS"), rss_mb()
    reset = reset_peak_rss()
    num_epochs = num_epochs or setting.cfg.run.log_every
    placed = place(setting, init_host(setting, num_seeds))
    compiled, compile_times = compile_chunk(setting.step_cfg, placed, num_epochs)
    state = placed.state
    for i in range(2):
        state, _ = call_chunk(compiled, state, placed.windows, i * num_epochs)
    analysis = compiled.compiled.memory_analysis()
    sizes = {k: getattr(analysis, k) / 2**20 for k in ("argument_size_in_bytes", "output_size_in_bytes",
                                                        "temp_size_in_bytes", "generated_code_size_in_bytes")
             if analysis is not None and hasattr(analysis, k)}
    return {"setting": name, "seeds": num_seeds, "devices": placed.devices, "epochs_per_call": num_epochs,
            "batching": placed.batching, "rss_after_data_mb": after_data,
            "peak_rss_data_mb": data_peak, "peak_rss_program_mb": status_mb("VmHWM") if reset else None,
            "peak_rss_mb": rss_mb(), "xla_mb": sizes, **compile_times}


def memory_subprocess(name: str, num_seeds: int, num_epochs: int | None, overrides) -> dict:
    """`memory_probe` in a fresh process (the same XLA_FLAGS), so its peak RSS is its own."""
    result, proc = in_fresh_process("memory", "memory_probe", [name, num_seeds, num_epochs, list(overrides)], REPO)
    return result if result is not None else {"setting": name, "seeds": num_seeds, "error": proc.stderr[-2000:]}
