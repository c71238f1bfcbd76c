"""Splitting a sweep's (grid point x scenario) runs into chunks, and computing one chunk.

A chunk is an independent unit of work: its inputs follow from the sweep and its index
alone (:func:`chunk_inputs`), so it can run anywhere and in any order. Every chunk of a
sweep has the same padded shape ``(grid points, scenarios)``, so each categorical block
(``variant``, ``restore``, ``K``) compiles once and numeric values never recompile.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow as pa

from apfjax import sweep_kernel
from apfjax.metrics import METRIC_KINDS, STATUS_NAMES
from apfjax.params import Params
from apfjax.scenarios import Scenarios
from apfjax.sweep.spec import SweepSpec

DEFAULT_MEMORY_MB = 512
MAX_CHUNK_RUNS = 65_536  # keeps progress fine-grained; larger chunks gain little


def bytes_per_run(K: int, capacity: int) -> int:
    """Working memory of one run inside a chunk (measured peak, rounded up): a few
    heading-sized temporaries and per-obstacle terms, float32, plus the carry."""
    return 4 * (6 * K + 10 * capacity + 64)


def default_chunk_runs(K: int, capacity: int, memory_mb: float = DEFAULT_MEMORY_MB) -> int:
    """Runs per chunk that fit ``memory_mb`` of working memory (at most MAX_CHUNK_RUNS)."""
    return int(max(1, min(MAX_CHUNK_RUNS, memory_mb * 2**20 // bytes_per_run(K, capacity))))


@dataclasses.dataclass(frozen=True)
class Chunk:
    index: int
    grid: tuple[int, int]  # grid indices [g0, g1)
    scenarios: tuple[int, int]  # scenario indices [s0, s1)
    shape: tuple[int, int]  # padded (grid points, scenarios), the same for every chunk

    @property
    def runs(self) -> int:
        return (self.grid[1] - self.grid[0]) * (self.scenarios[1] - self.scenarios[0])


@dataclasses.dataclass(frozen=True)
class ChunkPlan:
    chunk_runs: int
    chunks: tuple[Chunk, ...]
    block: int  # grid points of the largest categorical block

    def __len__(self) -> int:
        return len(self.chunks)


def plan_chunks(spec: SweepSpec, n_scenarios: int, chunk_runs: int) -> ChunkPlan:
    """Chunks covering every (grid point, scenario) once, in grid-index order.

    A chunk never spans two categorical blocks (:attr:`SweepSpec.blocks`; they may differ
    in size, since each variant sweeps only the axes it reads). With ``S >= chunk_runs`` a
    chunk holds one grid point and a block of scenarios, else several grid points and all
    scenarios. Either way its real runs come first in run order (grid point major) and the
    padding after them, so the kernel skips the padding by counting.
    """
    S = n_scenarios
    sizes = [b.size for b in spec.blocks]
    largest = max(sizes)
    if S >= chunk_runs:
        sb, gb = chunk_runs, 1
    else:
        sb, gb = S, max(1, min(largest, chunk_runs // S))
    chunks = []
    for block in spec.blocks:
        end = block.start + block.size
        for g0 in range(block.start, end, gb):
            g1 = min(g0 + gb, end)
            for s0 in range(0, S, sb):
                chunks.append(Chunk(len(chunks), (g0, g1), (s0, min(s0 + sb, S)), (gb, sb)))
    return ChunkPlan(chunk_runs=chunk_runs, chunks=tuple(chunks), block=largest)


@dataclasses.dataclass(frozen=True)
class ChunkInputs:
    chunk: Chunk
    scenarios: Scenarios  # padded to chunk.shape[1] scenarios
    params: Params  # numeric fields of shape (chunk.shape[0],)
    dtype: str
    max_steps: int


def chunk_inputs(spec: SweepSpec, chunk: Chunk, scenarios: Scenarios, dtype: str | None = None) -> ChunkInputs:
    """The padded inputs of ``chunk``; ``scenarios`` is ``spec.load_scenarios()``."""
    gb, sb = chunk.shape
    g = np.arange(chunk.grid[0], chunk.grid[1])
    g = np.concatenate([g, np.full(gb - len(g), g[-1])])  # pad by repeating the last point
    s = np.arange(chunk.scenarios[0], chunk.scenarios[1])
    s = np.concatenate([s, np.full(sb - len(s), s[-1])])
    params = Params.stack(spec.grid_point(i) for i in g)
    return ChunkInputs(chunk, scenarios.subset(s), params, dtype or spec.dtype, spec.max_steps)


class Kernel:
    """Compiles and runs chunks; one compiled program per (categorical block, shape).

    A chunk runs as a work queue (:func:`apfjax.sweep_kernel.simulate_queue`): ``lanes``
    runs step together and a finished run's lane takes the next pending run, so a
    chunk costs the steps its runs take, not ``max_steps`` for every run, and it ends
    when its last run does.
    """

    LANES = 4096

    def __init__(self, lanes: int = LANES):
        self.lanes = lanes
        self._compiled = {}
        self.compile_s = 0.0
        self.kernel_s = 0.0

    def run(self, inputs: ChunkInputs) -> dict[str, np.ndarray]:
        """The metrics of every real (unpadded) run of the chunk, as flat arrays in
        (grid index, scenario index) order, with ``grid_index`` and ``scenario_index``."""
        chunk, params = inputs.chunk, inputs.params
        with jax.enable_x64(inputs.dtype == "float64"):
            args = (inputs.scenarios.batch(inputs.dtype), params.as_arrays(inputs.dtype))
            key = (params.K, params.restore, params.variant, inputs.dtype, inputs.max_steps, chunk.shape, inputs.scenarios.capacity)
            if key not in self._compiled:
                t = time.perf_counter()
                devices = tuple(jax.devices())
                if len(devices) > 1:
                    lowered = sweep_kernel.simulate_queue_sharded_jit.lower(
                        *args, jnp.asarray(0, jnp.int32), max_steps=inputs.max_steps, lanes=self.lanes, devices=devices)
                else:
                    lowered = sweep_kernel.simulate_queue_jit.lower(
                        *args, jnp.asarray(0, jnp.int32), max_steps=inputs.max_steps, lanes=self.lanes)
                self._compiled[key] = lowered.compile()
                self.compile_s += time.perf_counter() - t
            t = time.perf_counter()
            metrics = self._compiled[key](*args, jnp.asarray(chunk.runs, jnp.int32))  # padding is never run
            metrics = jax.tree.map(np.asarray, jax.block_until_ready(metrics))
            self.kernel_s += time.perf_counter() - t
        ng = chunk.grid[1] - chunk.grid[0]
        ns = chunk.scenarios[1] - chunk.scenarios[0]
        out = {
            "grid_index": np.repeat(np.arange(chunk.grid[0], chunk.grid[1], dtype=np.int32), ns),
            "scenario_index": np.tile(np.arange(chunk.scenarios[0], chunk.scenarios[1], dtype=np.int32), ng),
        }
        for name, values in metrics._asdict().items():
            out[name] = values[:ng, :ns].reshape(-1)
        return out


MAY_BE_INFINITE = ("min_clearance",)  # +inf without obstacles


def non_finite(metrics: dict[str, np.ndarray]) -> str | None:
    """Name of the first real metric with a NaN (or an infinity where none can be), else None."""
    reals = [name for name, kind in METRIC_KINDS.items() if kind == "real"]
    for name in reals:
        if name not in MAY_BE_INFINITE and not np.isfinite(metrics[name]).all():
            return name
    for name in reals:
        if name in MAY_BE_INFINITE and np.isnan(metrics[name]).any():
            return name
    return None


COLUMN_TYPES = {"code": pa.string(), "count": pa.int32(), "real": pa.float64()}  # a metric's kind -> its column
METRIC_TYPES = {name: COLUMN_TYPES[kind] for name, kind in METRIC_KINDS.items()}  # in apfjax.metrics.Metrics order


def metrics_table(metrics: dict[str, np.ndarray]) -> pa.Table:
    """A chunk's rows: grid_index, scenario_index and the metrics (status as a string)."""
    cols = {
        "grid_index": pa.array(metrics["grid_index"], pa.int32()),
        "scenario_index": pa.array(metrics["scenario_index"], pa.int32()),
    }
    names = np.asarray(STATUS_NAMES, dtype=object)
    for name, typ in METRIC_TYPES.items():
        if METRIC_KINDS[name] == "code":
            cols[name] = pa.array(names[metrics[name]], typ)
        else:
            cols[name] = pa.array(np.asarray(metrics[name]).astype(typ.to_pandas_dtype()), typ)
    return pa.table(cols)
