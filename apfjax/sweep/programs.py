"""Computing a chunk: which compiled program runs it, compiled once per process (and
read from the persistent compilation cache when one is on, :mod:`apfjax.compile_cache`).

A chunk with at most ``lanes`` runs holds each run in a lane of its own and steps them
all together, writing their trajectories as it goes
(:func:`apfjax.kernels.simulate_block_grid`): the recording then takes the logged
runs' paths from the very computation that gave the table, and needs no second program.
A larger chunk runs as a work queue (:func:`apfjax.kernels.simulate_queue`):
``lanes`` runs step together and a finished run's lane takes the next pending run, so a
chunk costs the steps its runs take, not ``max_steps`` for every run.

Which program runs a chunk follows from the chunk's shape, ``max_steps`` and the dtype
alone (never from what is recorded), so a resumed sweep computes every chunk with the
program an uninterrupted one would have used.
"""

from __future__ import annotations

import time

import jax
import numpy as np

from apfjax import compile_cache, culling, kernels
from apfjax.sweep.chunks import ChunkInputs

KEPT_TRAJECTORY_BYTES = 64 * 2**20  # a small chunk keeps its trajectories when they take at most this


def trajectory_bytes(runs: int, max_steps: int, dtype: str) -> int:
    """Memory of the trajectories of ``runs`` runs: positions (max_steps + 1, 2) and w2cur (max_steps,)."""
    return runs * (3 * max_steps + 2) * np.dtype(dtype).itemsize


def program_of(inputs: ChunkInputs, lanes: int) -> tuple:
    """``(kind, trajectories)``: "block" (every run in a lane of its own; ``trajectories``:
    it keeps them) or "queue" (a work queue of ``lanes`` lanes; trajectories False)."""
    gb, sb = inputs.chunk.shape
    if gb * sb > lanes:
        return "queue", False
    return "block", trajectory_bytes(gb * sb, inputs.max_steps, inputs.dtype) <= KEPT_TRAJECTORY_BYTES


class Kernel:
    """Compiles and runs chunks; one compiled program per (variant, K, collision check, dtype, shape, program kind)."""

    LANES = 4096

    def __init__(self, lanes: int = LANES):
        compile_cache.listen()
        self.lanes = lanes
        self._compiled = {}
        self._loaded: set = set()  # the programs loaded as kept executables
        self.compile_s = 0.0
        self.kernel_s = 0.0

    def program_key(self, inputs: ChunkInputs) -> tuple:
        """The key of the program that runs ``inputs`` (chunks with equal keys share one)."""
        params = inputs.params
        return (params.K, params.variant, params.collision_check, inputs.dtype, inputs.max_steps, inputs.chunk.shape, inputs.scenarios.capacity,
                inputs.cull, *program_of(inputs, self.lanes))

    def arguments(self, inputs: ChunkInputs, n_runs: int, kind: str):
        """The program's arguments: (batch, params, n_runs[, first_run], gradual)."""
        params, gradual = kernels.without_restore(inputs.params)
        args = (inputs.scenarios.batch(inputs.dtype), params.as_arrays(inputs.dtype), jax.device_put(np.int32(n_runs)))
        if kind == "queue" and len(self.devices(inputs)) == 1:
            args += (jax.device_put(np.int32(0)),)  # first_run
        return (*args, gradual)

    def devices(self, inputs: ChunkInputs) -> tuple:
        """The JAX devices a chunk's program runs on: every one, split by shard_map, except
        for culled capacities (above 20 obstacle slots, :mod:`apfjax.culling`), whose
        one-device program XLA spreads over the cores itself: measured at 100 obstacles
        (16,384 runs, two cores), 3.5 M useful scenario-steps/s on one device against 1.9 on
        two. (Since the queue refills at most REFILL_LANES lanes a block the two are close:
        3.4 against 3.2 at 16,384 runs, 3.5 against 3.9 at 32,768.)"""
        devices = tuple(jax.devices())
        if len(devices) > 1 and culling.choose_layout(inputs.scenarios.capacity, self.lanes, inputs.cull) is not None:
            return devices[:1]
        return devices

    def programs(self, inputs: list[ChunkInputs]) -> tuple[int, int]:
        """``(programs, kept)``: how many programs these chunks need that this kernel has
        not compiled yet, and how many of those the compile cache keeps ready."""
        first = {}
        for i in inputs:
            first.setdefault(self.program_key(i), i)
        new = {key: i for key, i in first.items() if key not in self._compiled}
        kept = 0
        for key, i in new.items():
            with jax.enable_x64(i.dtype == "float64"):
                kept += compile_cache.has_executable((key, self.lanes), self.arguments(i, 0, key[-2]))
        return len(new), kept

    def compile(self, inputs: ChunkInputs, *, kept: bool = True):
        """The compiled program for ``inputs`` (compiled on first use; ``kept``: or loaded
        from the compile cache's kept executables)."""
        key = self.program_key(inputs)
        if key in self._compiled:
            return self._compiled[key]
        kind, trajectories = key[-2:]
        t = time.perf_counter()
        with jax.enable_x64(inputs.dtype == "float64"):
            args = self.arguments(inputs, 0, kind)
            loaded = compile_cache.load_executable((key, self.lanes), args) if kept else None
            if loaded is not None:  # the very executable an earlier process compiled: nothing traced or compiled
                self._compiled[key] = loaded
                self._loaded.add(key)
                self.compile_s += time.perf_counter() - t
                return loaded
            devices = self.devices(inputs)
            if kind == "block":
                lowered = kernels.simulate_block_grid_jit.lower(*args, max_steps=inputs.max_steps, trajectories=trajectories,
                                                                devices=devices if len(devices) > 1 else None, cull=inputs.cull)
            # The queue without a narrower tail: at a chunk's 4,096 lanes it gained about 3% for
            # 0.9 s more compile time (kernels.TAIL_SHARE), which a sweep's compile-bound cold
            # start would pay.
            elif len(devices) > 1:
                lowered = kernels.simulate_queue_sharded_jit.lower(*args, max_steps=inputs.max_steps, lanes=self.lanes,
                                                                   devices=devices, cull=inputs.cull, tail=0)
            else:
                lowered = kernels.simulate_queue_jit.lower(*args, max_steps=inputs.max_steps, lanes=self.lanes, cull=inputs.cull,
                                                           tail=0)
            hits = compile_cache.counts()["hits"]
            self._compiled[key] = lowered.compile()
            # An executable JAX took from its own persistent cache serializes without all of its code (XLA CPU: it
            # loads, then fails with "Function ... not found"), so only one compiled here is kept.
            if compile_cache.counts()["hits"] == hits:
                compile_cache.store_executable((key, self.lanes), args, self._compiled[key])
        self.compile_s += time.perf_counter() - t
        return self._compiled[key]

    def run(self, inputs: ChunkInputs) -> dict[str, np.ndarray]:
        """The metrics of every real (unpadded) run of the chunk, as flat arrays in
        (grid index, scenario index) order, with ``grid_index`` and ``scenario_index``;
        with ``positions`` (n, max_steps + 1, 2) and ``w2cur`` (n, max_steps) too when
        the chunk's program keeps trajectories."""
        chunk = inputs.chunk
        program = self.compile(inputs)
        key = self.program_key(inputs)
        kind = key[-2]
        t = time.perf_counter()
        with jax.enable_x64(inputs.dtype == "float64"):
            args = self.arguments(inputs, chunk.runs, kind)  # padding is never run
            try:
                result = jax.block_until_ready(program(*args))
            except jax.errors.JaxRuntimeError:
                if key not in self._loaded:
                    raise
                # a kept executable that does not run here: forgotten, and the program compiled in this process
                compile_cache.forget_executable((key, self.lanes), self.arguments(inputs, 0, kind))
                self._compiled.pop(key)
                self._loaded.discard(key)
                self.kernel_s += time.perf_counter() - t
                program = self.compile(inputs, kept=False)
                t = time.perf_counter()
                result = jax.block_until_ready(program(*args))
            metrics, trajectories = result if kind == "block" else (result, None)
            metrics = jax.tree.map(np.asarray, metrics)
            trajectories = None if trajectories is None else jax.tree.map(np.asarray, trajectories)
        self.kernel_s += time.perf_counter() - t
        ng = chunk.grid[1] - chunk.grid[0]
        ns = chunk.scenarios[1] - chunk.scenarios[0]
        out = {
            "grid_index": np.repeat(np.arange(chunk.grid[0], chunk.grid[1], dtype=np.int32), ns),
            "scenario_index": np.tile(np.arange(chunk.scenarios[0], chunk.scenarios[1], dtype=np.int32), ng),
        }
        for name, values in metrics._asdict().items():
            out[name] = values[:ng, :ns].reshape(-1)
        if trajectories is not None:
            out["positions"] = trajectories.position[:ng, :ns].reshape((ng * ns,) + trajectories.position.shape[2:])
            out["w2cur"] = trajectories.w2cur[:ng, :ns].reshape((ng * ns,) + trajectories.w2cur.shape[2:])
        return out
