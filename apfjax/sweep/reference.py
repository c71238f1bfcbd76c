"""The shortest-path reference of a sweep's scenarios, stored in the run folder.

``reference.parquet`` holds one row per scenario (``scenario_index``, ``scenario``,
``feasible``, ``shortest_length`` and the exact ``pieces`` of the path). It is computed
once per sweep, before the chunks run, checksummed in the manifest and read back (and
verified) on ``--resume`` instead of being computed again. The chunks themselves never
need it: its columns join ``results.parquet`` by scenario when the tables are written.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from apfjax.files import sha256_bytes, write_bytes
from apfjax.scenarios import Scenarios
from apfjax.tangent_graph import Piece, ShortestPaths, polyline

FILE = "reference.parquet"

_PIECE = pa.struct([
    ("kind", pa.string()), ("x0", pa.float64()), ("y0", pa.float64()), ("x1", pa.float64()), ("y1", pa.float64()),
    ("length", pa.float64()), ("cx", pa.float64()), ("cy", pa.float64()), ("radius", pa.float64()),
    ("angle0", pa.float64()), ("sweep", pa.float64()),
])


def to_table(reference: ShortestPaths, scenarios: Scenarios) -> pa.Table:
    """(S rows) the reference as a table, pieces exact (float64)."""
    pieces = [[{"kind": p.kind, "x0": float(p.start[0]), "y0": float(p.start[1]), "x1": float(p.end[0]), "y1": float(p.end[1]),
                "length": p.length, "cx": float(p.center[0]), "cy": float(p.center[1]), "radius": p.radius, "angle0": p.angle0,
                "sweep": p.sweep} for p in parts] for parts in reference.pieces]
    return pa.table({
        "scenario_index": pa.array(np.arange(len(scenarios), dtype=np.int32)),
        "scenario": pa.array(scenarios.names, pa.string()),
        "feasible": pa.array(reference.feasible),
        "shortest_length": pa.array(reference.length, pa.float64()),
        "pieces": pa.array(pieces, pa.list_(_PIECE)),
    })


def from_table(table: pa.Table, scenarios: Scenarios) -> ShortestPaths | None:
    """The reference back from its table; None unless it matches ``scenarios`` row for row."""
    if (table.num_rows != len(scenarios) or table.column("scenario").to_pylist() != list(scenarios.names)
            or not np.array_equal(table.column("scenario_index").to_numpy(), np.arange(len(scenarios)))):
        return None
    parts = []
    for row in table.column("pieces").to_pylist():
        parts.append(tuple(Piece(p["kind"], np.array([p["x0"], p["y0"]]), np.array([p["x1"], p["y1"]]), p["length"],
                                 np.array([p["cx"], p["cy"]]), p["radius"], p["angle0"], p["sweep"]) for p in row))
    feasible = table.column("feasible").to_numpy(zero_copy_only=False).astype(bool)
    paths = [polyline(scenarios.start[s], parts[s]) if feasible[s] else np.zeros((0, 2)) for s in range(len(scenarios))]
    return ShortestPaths(feasible, table.column("shortest_length").to_numpy().astype(np.float64), paths, parts)


def write(out, reference: ShortestPaths, scenarios: Scenarios) -> dict:
    """Write ``out/reference.parquet``; returns its manifest record {sha256, rows}."""
    sink = pa.BufferOutputStream()
    pq.write_table(to_table(reference, scenarios), sink, compression="zstd")
    data = sink.getvalue().to_pybytes()
    write_bytes(out / FILE, data)
    return {"sha256": sha256_bytes(data), "rows": len(scenarios)}


def read(out, record: dict | None, scenarios: Scenarios) -> ShortestPaths | None:
    """The stored reference if ``record`` (from the manifest) vouches for the file and it
    matches ``scenarios``; None when missing, changed or unreadable."""
    path = out / FILE
    if not record or not path.is_file():
        return None
    data = path.read_bytes()
    if sha256_bytes(data) != record.get("sha256") or record.get("rows") != len(scenarios):
        return None
    try:
        return from_table(pq.read_table(pa.BufferReader(data)), scenarios)
    except (pa.ArrowException, OSError, KeyError):
        return None
