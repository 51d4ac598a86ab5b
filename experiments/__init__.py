"""Entry points. Importing this package, before JAX starts, gives XLA one host device per core
(unless XLA_FLAGS already says otherwise), so the seed axis can be sharded across the cores."""

import os as _os

if "xla_force_host_platform_device_count" not in _os.environ.get("XLA_FLAGS", ""):
    _count = max(1, min(len(_os.sched_getaffinity(0)), 8))
    _os.environ["XLA_FLAGS"] = (
        _os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={_count}"
    ).strip()
