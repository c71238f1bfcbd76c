"""JAX's CPU devices: one per core, so that the sweep's kernels split their runs over
every core. The device count must be set before JAX starts its backend, so it is set by
an entry point (the command line, a benchmark, a user's script), never at import."""

from __future__ import annotations

import os


def host_cores() -> int:
    """The CPU cores this process may run on (its affinity, where the system tells)."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))


def use_all_cores() -> None:
    """Give JAX one CPU device per core, unless XLA_FLAGS already sets
    ``--xla_force_host_platform_device_count`` or the environment sets
    ``JAX_NUM_CPU_DEVICES``. Call it before JAX computes anything (``import apfjax;
    apfjax.use_all_cores()`` at the top of a script). Before JAX is imported this sets
    ``JAX_NUM_CPU_DEVICES`` in this process's environment, which JAX reads when it is
    imported (so the command line pays no JAX start-up before it needs JAX); after, it
    sets ``jax_num_cpu_devices``. Once JAX's backend is running the count cannot change,
    and this keeps what it has."""
    import sys

    cores = host_cores()
    if cores == 1 or "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return
    if "jax" not in sys.modules:
        os.environ.setdefault("JAX_NUM_CPU_DEVICES", str(cores))
        return
    import jax

    if jax.config.jax_num_cpu_devices >= 1 and "JAX_NUM_CPU_DEVICES" in os.environ:
        return  # the environment chose
    try:
        jax.config.update("jax_num_cpu_devices", cores)
    except RuntimeError:  # the backend is already running
        pass
