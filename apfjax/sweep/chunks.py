"""Splitting a sweep's (grid point x scenario) runs into chunks, and a chunk's table.

A chunk is an independent unit of work: its inputs follow from the sweep and its index
alone (:func:`chunk_inputs`), so it can run anywhere and in any order. Every chunk of a
sweep has the same padded shape ``(grid points, scenarios)``, so each program (``variant``
and ``K``; the restore rule is a traced value) compiles once and numeric values never
recompile. Computing a chunk is :class:`apfjax.sweep.programs.Kernel`'s (it needs JAX; this
module does not).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pyarrow as pa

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
class ChunkLayout:
    chunk_runs: int
    chunks: tuple[Chunk, ...]
    block: int  # grid points of the largest categorical block

    def __len__(self) -> int:
        return len(self.chunks)


def layout_chunks(spec: SweepSpec, n_scenarios: int, chunk_runs: int) -> ChunkLayout:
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
    return ChunkLayout(chunk_runs=chunk_runs, chunks=tuple(chunks), block=largest)


@dataclasses.dataclass(frozen=True)
class ChunkInputs:
    chunk: Chunk
    scenarios: Scenarios  # padded to chunk.shape[1] scenarios
    params: Params  # numeric fields of shape (chunk.shape[0],)
    dtype: str
    max_steps: int
    cull: str | int = "auto"  # the obstacle culling of the chunk's block (block_cull)


def chunk_inputs(spec: SweepSpec, chunk: Chunk, scenarios: Scenarios, dtype: str | None = None) -> ChunkInputs:
    """The padded inputs of ``chunk``; ``scenarios`` is ``spec.load_scenarios()``."""
    gb, sb = chunk.shape
    g = np.arange(chunk.grid[0], chunk.grid[1])
    g = np.concatenate([g, np.full(gb - len(g), g[-1])])  # pad by repeating the last point
    s = np.arange(chunk.scenarios[0], chunk.scenarios[1])
    s = np.concatenate([s, np.full(sb - len(s), s[-1])])
    params = Params.stack(spec.grid_point(i) for i in g)
    dtype = dtype or spec.dtype
    block = next(b for b in spec.blocks if b.start <= chunk.grid[0] < b.start + b.size)
    return ChunkInputs(chunk, scenarios.subset(s), params, dtype, spec.max_steps, block_cull(spec, block, scenarios, dtype))


BLOCK_CULL_POINTS = 32  # grid points of a block whose runs block_cull samples
_block_culls: dict = {}


def block_cull(spec: SweepSpec, block, scenarios: Scenarios, dtype: str) -> str | int:
    """The ``cull`` of every chunk of ``block`` (:func:`apfjax.culling.measured_cull` over
    up to :data:`BLOCK_CULL_POINTS` of its grid points, spread evenly, and every
    scenario): a function of the sweep alone, so that a resumed sweep runs each chunk
    with the program an uninterrupted one used. Computed once a process per block."""
    from apfjax import culling

    if culling.default_capacity(scenarios.capacity) is None:
        return "auto"
    key = (id(spec), id(scenarios), block.start, dtype)
    kept = _block_culls.get(key)
    if kept is not None and kept[0] is spec and kept[1] is scenarios:
        return kept[2]
    import jax

    points = np.unique(np.linspace(block.start, block.start + block.size - 1, min(block.size, BLOCK_CULL_POINTS)).round().astype(int))
    with jax.enable_x64(dtype == "float64"):
        params = Params.stack(spec.grid_point(int(i)) for i in points).as_arrays(dtype)
        cull = culling.measured_cull(scenarios.batch(dtype), params, grid=True)
    if len(_block_culls) >= 8:  # (each keeps its spec and scenarios)
        _block_culls.clear()
    _block_culls[key] = (spec, scenarios, cull)
    return cull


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
