"""Executors: where a sweep's chunks run. Each yields ``(chunk, metrics)`` as chunks
finish, in any order; the runner writes them and records them in the manifest, the same
way whatever the executor.

* :class:`LocalExecutor`: this process, chunk after chunk, on every local JAX device.
* :class:`RayExecutor`: one Ray task per chunk on a Ray cluster (``pip install
  "apfjax[ray]"``). A worker rebuilds nothing but the chunk's inputs, from the sweep and
  the chunk, and runs the same compiled code as the local executor: it gives its JAX as
  many CPU devices as the local executor has on the driver's machine, because the program
  depends on the device count (one device: :func:`apfjax.kernels.simulate_queue`; several:
  its sharded form), and in float32 the two can round a run differently (in the one-device
  program the runs in a chunk's last few lanes take the scalar remainder of XLA's
  vectorised loops, which rounds differently from the vector body).
"""

from __future__ import annotations

import collections
import os
import re
import time
from typing import Iterable, Iterator

from apfjax.devices import host_cores
from apfjax.errors import InputError
from apfjax.scenarios import Scenarios
from apfjax.sweep import chunks as chunking
from apfjax.sweep.spec import SweepSpec

RAY_RETRIES = 3


class LocalExecutor:
    name = "local"

    def __init__(self):
        self.kernel = None

    @property
    def compile_s(self) -> float:
        return self.kernel.compile_s if self.kernel else 0.0

    @property
    def kernel_s(self) -> float:
        return self.kernel.kernel_s if self.kernel else 0.0

    def programs(self, spec: SweepSpec, scenarios: Scenarios, pending: list[chunking.Chunk]) -> tuple[int, int]:
        """``(programs, kept)``: the compiled programs :meth:`run` will need for these chunks,
        and how many of them the compile cache keeps ready (loaded, not compiled)."""
        from apfjax.sweep.programs import Kernel

        self.kernel = self.kernel or Kernel()
        return self.kernel.programs([chunking.chunk_inputs(spec, c, scenarios) for c in pending])

    def run(self, spec: SweepSpec, scenarios: Scenarios, pending: Iterable[chunking.Chunk]) -> Iterator:
        from apfjax.sweep.programs import Kernel

        self.kernel = self.kernel or Kernel()
        for chunk in pending:
            yield chunk, self.kernel.run(chunking.chunk_inputs(spec, chunk, scenarios))

    def describe(self) -> dict:
        return {"executor": "local"}

    def close(self) -> None:
        pass


def local_device_count() -> int:
    """The JAX CPU devices ``apfjax sweep`` gives the local executor on this machine
    (:func:`apfjax.cli.use_all_cores`): ``jax_num_cpu_devices`` where this process set
    it, else XLA_FLAGS's ``--xla_force_host_platform_device_count``, else one per core.
    Reads the configuration only; starts no JAX backend."""
    import jax

    if jax.config.jax_num_cpu_devices >= 1:
        return int(jax.config.jax_num_cpu_devices)
    forced = re.search(r"--xla_force_host_platform_device_count=(\d+)", os.environ.get("XLA_FLAGS", ""))
    if forced:
        return max(1, int(forced.group(1)))
    return host_cores()


_WORKER_KERNEL = None


def _worker_devices(count: int) -> str:
    """Give this worker process's JAX ``count`` CPU devices, before its backend starts
    (a Ray worker is a fresh process that nobody else configures), so that it compiles
    the program the driver's local executor compiles. Returns what it got ("2 cpu")."""
    import jax

    try:
        jax.config.update("jax_num_cpu_devices", count)
    except RuntimeError:  # this process's JAX was already running (another task's code): keep its devices
        pass
    devices = jax.devices()
    return f"{len(devices)} {devices[0].platform}"


def _ray_chunk(spec: SweepSpec, scenarios: Scenarios, chunk: chunking.Chunk, devices: int):
    """Ray task body: one chunk's metrics, with this worker's timings, node and devices."""
    global _WORKER_KERNEL
    import ray

    if _WORKER_KERNEL is None:  # one kernel (and its compiled programs) per worker process
        from apfjax.sweep.programs import Kernel

        _WORKER_KERNEL = Kernel(), _worker_devices(devices)
    kernel, got = _WORKER_KERNEL
    c0, k0 = kernel.compile_s, kernel.kernel_s
    metrics = kernel.run(chunking.chunk_inputs(spec, chunk, scenarios))
    for name in ("positions", "w2cur"):  # the trajectories stay here: the driver replays the runs it logs
        metrics.pop(name, None)
    return metrics, kernel.compile_s - c0, kernel.kernel_s - k0, ray.get_runtime_context().get_node_id(), got


def _init_local_ray(ray, **kwargs) -> None:
    """``ray.init`` of a local instance all of whose servers (GCS, raylet, workers, agents)
    listen on the loopback address only. Ray, unauthenticated by default, binds them to all
    interfaces or to the node's address unless that address is the loopback one, and it
    takes the address from the network even when given ``_node_ip_address="127.0.0.1"``,
    except with its cluster switch off (``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``, its default
    on Windows and macOS, read at import into ``ray_constants.ENABLE_RAY_CLUSTER``). So the
    switch is off for the start, in the environment the Ray processes inherit and in the
    constant, and put back after it; a start on any other address is refused."""
    from ray._private import ray_constants

    name = getattr(ray_constants, "ENABLE_RAY_CLUSTERS_ENV_VAR", "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER")
    saved_env, saved_flag = os.environ.get(name), getattr(ray_constants, "ENABLE_RAY_CLUSTER", None)
    os.environ[name] = "0"
    ray_constants.ENABLE_RAY_CLUSTER = False
    try:
        ray.init(**kwargs)
    finally:
        if saved_env is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = saved_env
        if saved_flag is None:
            del ray_constants.ENABLE_RAY_CLUSTER
        else:
            ray_constants.ENABLE_RAY_CLUSTER = saved_flag
    ip = ray.util.get_node_ip_address()
    if ip not in ("127.0.0.1", "::1"):
        ray.shutdown()
        raise RuntimeError(f"the local Ray instance would listen on {ip}, not on the loopback address only")


class RayExecutor:
    """Chunks as Ray tasks. ``address``: what ``ray.init`` takes (``auto``,
    ``ray://host:port``); None starts a local Ray instance with one worker per core,
    listening on 127.0.0.1 only. A task that fails or loses its worker is retried
    RAY_RETRIES times, then reported. ``devices``: the JAX CPU devices each worker gives
    itself (default :func:`local_device_count`, the local executor's, so that both
    compile the same program and write identical tables)."""

    name = "ray"

    def __init__(self, address: str | None = None, retries: int = RAY_RETRIES, devices: int | None = None):
        try:
            import ray
        except ImportError:
            raise InputError('Ray is not installed; install it with: pip install "apfjax[ray]"', source="command line",
                             field="--executor") from None
        self.ray = ray
        self.retries = retries
        self.devices = local_device_count() if devices is None else int(devices)
        self.started_here = False
        t = time.perf_counter()
        if not ray.is_initialized():
            try:
                if address is None:
                    _init_local_ray(ray, include_dashboard=False, log_to_driver=False, configure_logging=False,
                                    object_store_memory=256 * 2**20)
                else:
                    ray.init(address=address, log_to_driver=False, configure_logging=False)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                if address is None:
                    raise InputError(f"cannot start a local Ray instance ({exc})".replace("\n", " "),
                                     source="command line", field="--executor") from None
                raise InputError(f"cannot reach the Ray cluster at {address!r} ({exc})".replace("\n", " "),
                                 source="command line", field="--address") from None
            self.started_here = True
        self.init_s = time.perf_counter() - t
        self.cluster_cpus = ray.cluster_resources().get("CPU")
        self.compile_s = 0.0
        self.kernel_s = 0.0
        self.runs_per_node: dict[str, int] = collections.Counter()
        self.kernel_s_per_node: dict[str, float] = collections.Counter()
        self.devices_per_node: dict[str, set] = collections.defaultdict(set)
        self.task_s: list[float] = []

    def run(self, spec: SweepSpec, scenarios: Scenarios, pending: Iterable[chunking.Chunk]) -> Iterator:
        ray = self.ray
        from apfjax.errors import SweepError

        task = ray.remote(num_cpus=1, max_retries=self.retries, retry_exceptions=True)(_ray_chunk)
        spec_ref, scen_ref = ray.put(spec), ray.put(scenarios)
        started = {}
        futures = {}
        for chunk in pending:
            ref = task.remote(spec_ref, scen_ref, chunk, self.devices)
            futures[ref] = chunk
            started[ref] = time.perf_counter()
        while futures:
            ready, _ = ray.wait(list(futures), num_returns=1)
            for ref in ready:
                chunk = futures.pop(ref)
                try:
                    metrics, compile_s, kernel_s, node, devices = ray.get(ref)
                except ray.exceptions.RayError as exc:
                    first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                    raise SweepError(f"chunk {chunk.index} failed after {self.retries} retries on Ray: {first}") from None
                self.compile_s += compile_s
                self.kernel_s += kernel_s
                self.runs_per_node[node] += chunk.runs
                self.kernel_s_per_node[node] += kernel_s
                self.devices_per_node[node].add(devices)
                self.task_s.append(time.perf_counter() - started[ref])
                yield chunk, metrics

    def describe(self) -> dict:
        nodes = {
            node[:12]: {"runs": runs, "kernel_s": round(self.kernel_s_per_node[node], 3),
                        "runs_per_s": round(runs / self.kernel_s_per_node[node], 1) if self.kernel_s_per_node[node] else None,
                        "devices": sorted(self.devices_per_node[node])}
            for node, runs in self.runs_per_node.items()
        }
        return {"executor": "ray", "nodes": nodes, "retries": self.retries, "ray_init_s": round(self.init_s, 3),
                "cluster_cpus": self.cluster_cpus, "worker_cpu_devices": self.devices}

    def close(self) -> None:
        if self.started_here:
            self.ray.shutdown()
