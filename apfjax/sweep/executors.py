"""Executors: where a sweep's chunks run. Each yields ``(chunk, metrics)`` as chunks
finish, in any order; the runner writes them and records them in the manifest, the same
way whatever the executor.

* :class:`LocalExecutor`: this process, chunk after chunk, on every local JAX device.
* :class:`RayExecutor`: one Ray task per chunk on a Ray cluster (``pip install
  "apfjax[ray]"``). A worker rebuilds nothing but the chunk's inputs, from the sweep and
  the chunk, and runs the same compiled code as the local executor.
"""

from __future__ import annotations

import collections
import time
from typing import Iterable, Iterator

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

    def run(self, spec: SweepSpec, scenarios: Scenarios, pending: Iterable[chunking.Chunk]) -> Iterator:
        self.kernel = chunking.Kernel()
        for chunk in pending:
            yield chunk, self.kernel.run(chunking.chunk_inputs(spec, chunk, scenarios))

    def describe(self) -> dict:
        return {"executor": "local"}

    def close(self) -> None:
        pass


_WORKER_KERNEL = None


def _ray_chunk(spec: SweepSpec, scenarios: Scenarios, chunk: chunking.Chunk):
    """Ray task body: one chunk's metrics, with this worker's timings and node."""
    global _WORKER_KERNEL
    import ray

    if _WORKER_KERNEL is None:  # one kernel (and its compiled programs) per worker process
        _WORKER_KERNEL = chunking.Kernel()
    kernel = _WORKER_KERNEL
    c0, k0 = kernel.compile_s, kernel.kernel_s
    metrics = kernel.run(chunking.chunk_inputs(spec, chunk, scenarios))
    return metrics, kernel.compile_s - c0, kernel.kernel_s - k0, ray.get_runtime_context().get_node_id()


class RayExecutor:
    """Chunks as Ray tasks. ``address``: what ``ray.init`` takes (``auto``,
    ``ray://host:port``); None starts a local Ray instance with one worker per core.
    A task that fails or loses its worker is retried RAY_RETRIES times, then reported."""

    name = "ray"

    def __init__(self, address: str | None = None, retries: int = RAY_RETRIES):
        try:
            import ray
        except ImportError:
            raise InputError('Ray is not installed; install it with: pip install "apfjax[ray]"', source="command line",
                             field="--executor") from None
        self.ray = ray
        self.retries = retries
        self.started_here = False
        t = time.perf_counter()
        if not ray.is_initialized():
            try:
                if address is None:
                    ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False,
                             object_store_memory=256 * 2**20)
                else:
                    ray.init(address=address, log_to_driver=False, configure_logging=False)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                raise InputError(f"cannot reach the Ray cluster at {address!r} ({exc})".replace("\n", " "),
                                 source="command line", field="--address") from None
            self.started_here = True
        self.init_s = time.perf_counter() - t
        self.cluster_cpus = ray.cluster_resources().get("CPU")
        self.compile_s = 0.0
        self.kernel_s = 0.0
        self.runs_per_node: dict[str, int] = collections.Counter()
        self.kernel_s_per_node: dict[str, float] = collections.Counter()
        self.task_s: list[float] = []

    def run(self, spec: SweepSpec, scenarios: Scenarios, pending: Iterable[chunking.Chunk]) -> Iterator:
        ray = self.ray
        from apfjax.sweep.runner import SweepError

        task = ray.remote(num_cpus=1, max_retries=self.retries, retry_exceptions=True)(_ray_chunk)
        spec_ref, scen_ref = ray.put(spec), ray.put(scenarios)
        started = {}
        futures = {}
        for chunk in pending:
            ref = task.remote(spec_ref, scen_ref, chunk)
            futures[ref] = chunk
            started[ref] = time.perf_counter()
        while futures:
            ready, _ = ray.wait(list(futures), num_returns=1)
            for ref in ready:
                chunk = futures.pop(ref)
                try:
                    metrics, compile_s, kernel_s, node = ray.get(ref)
                except ray.exceptions.RayError as exc:
                    first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                    raise SweepError(f"chunk {chunk.index} failed after {self.retries} retries on Ray: {first}") from None
                self.compile_s += compile_s
                self.kernel_s += kernel_s
                self.runs_per_node[node] += chunk.runs
                self.kernel_s_per_node[node] += kernel_s
                self.task_s.append(time.perf_counter() - started[ref])
                yield chunk, metrics

    def describe(self) -> dict:
        nodes = {
            node[:12]: {"runs": runs, "kernel_s": round(self.kernel_s_per_node[node], 3),
                        "runs_per_s": round(runs / self.kernel_s_per_node[node], 1) if self.kernel_s_per_node[node] else None}
            for node, runs in self.runs_per_node.items()
        }
        return {"executor": "ray", "nodes": nodes, "retries": self.retries, "ray_init_s": round(self.init_s, 3),
                "cluster_cpus": self.cluster_cpus}

    def close(self) -> None:
        if self.started_here:
            self.ray.shutdown()
