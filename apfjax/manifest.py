"""The run folder's ``manifest.json`` as typed, immutable records, validated once on load.

A manifest says that a folder is apfjax's (``"format": "apfjax-sweep"``), which files
apfjax wrote there (listed *before* they are written), every finished chunk with its
SHA-256, the outputs' checksums, and what the sweep was (fingerprint, dtype, sizes,
versions, devices, sessions, timings). :meth:`Manifest.from_json` accepts exactly what
this apfjax can rely on and refuses the rest with a one-line :class:`InputError` naming
the field; :meth:`Manifest.to_json` writes it back. A change is a new record
(``dataclasses.replace`` or the ``with_*`` methods); nothing is changed in place.

Rules kept across versions: a manifest of a newer ``format_version`` is refused (this
apfjax cannot know what its fields mean); fields this apfjax does not know are kept as
they were (``extra``) and written back unchanged.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path
from types import MappingProxyType
from typing import Any, Mapping

from apfjax.errors import InputError, short

FORMAT = "apfjax-sweep"
FORMAT_VERSION = 1
FILE = "manifest.json"
CHUNK_PATTERN = "chunks/chunk-{index:06d}.parquet"
CHUNK_NAME = re.compile(r"chunks/chunk-(\d{6,})\.parquet")  # a name CHUNK_PATTERN makes
DTYPES = ("float32", "float64")
_SHA = re.compile(r"[0-9a-f]{64}")

__all__ = ["CHUNK_PATTERN", "ChunkEntry", "Chunks", "FILE", "FORMAT", "FORMAT_VERSION", "Manifest", "ReferenceEntry",
           "ReportEntry", "Session", "is_safe_relative"]


def _frozen(mapping: Mapping | None = None) -> Mapping:
    return MappingProxyType(dict(mapping or {}))


def _plain(value):
    """``value`` with its read-only mappings and tuples as JSON's objects and lists."""
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def is_safe_relative(name) -> bool:
    """A path inside the folder: relative, no ``..``, no empty part."""
    if not isinstance(name, str) or not name or name.startswith("/") or "\\" in name or "\x00" in name:
        return False
    return all(part not in ("", ".", "..") for part in name.split("/"))


def _int(value, lo: int = 0, hi: int | None = None) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= lo and (hi is None or value <= hi)


def _seconds(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value >= 0


class _Reader:
    """Field checks of one manifest file, each failing as 'is damaged (FIELD: why)'."""

    def __init__(self, source: str):
        self.source = source

    def damaged(self, field: str, why: str) -> InputError:
        return InputError(f"is damaged ({field}: {why}); apfjax will not guess which files are its own: "
                          "remove the folder yourself or choose another out folder", source=self.source)

    def need(self, data: dict, key: str, kind, where: str | None = None):
        value = data.get(key)
        if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
            name = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
            raise self.damaged(where or key, "missing" if key not in data else f"must be a {name}")
        return value

    def optional(self, data: dict, key: str, check, why: str, where: str | None = None):
        value = data.get(key)
        if value is not None and not check(value):
            raise self.damaged(where or key, f"{why}, got {short(value)}")
        return value

    def sha(self, value, where: str) -> str:
        if not isinstance(value, str) or not _SHA.fullmatch(value):
            raise self.damaged(where, "must be 64 hex digits")
        return value

    def checksums(self, data: dict, key: str) -> Mapping[str, str]:
        value = data.get(key, {})
        if value is None:
            value = {}
        if not isinstance(value, dict):
            raise self.damaged(key, "must be a table {file: SHA-256}")
        for name, sha in value.items():
            if not is_safe_relative(name):
                raise self.damaged(f"{key}", f"not a path inside the folder: {short(name)}")
            self.sha(sha, f"{key}.{name}")
        return _frozen(value)


def _extra(data: dict, known) -> Mapping:
    """The fields of record ``data`` this apfjax does not know, kept to be written back."""
    return _frozen({k: v for k, v in data.items() if k not in known})


@dataclasses.dataclass(frozen=True)
class ChunkEntry:
    """A finished chunk: its file's SHA-256 and row count, and the ``[first, end)`` grid
    and scenario ranges it covers."""

    index: int
    sha256: str
    rows: int
    grid: tuple[int, int]
    scenarios: tuple[int, int]
    extra: Mapping[str, Any] = dataclasses.field(default_factory=_frozen, compare=False)

    @property
    def file(self) -> str:
        return CHUNK_PATTERN.format(index=self.index)

    def to_json(self) -> dict:
        return {**_plain(self.extra), "index": self.index, "sha256": self.sha256, "rows": self.rows, "grid": list(self.grid),
                "scenarios": list(self.scenarios)}


@dataclasses.dataclass(frozen=True)
class Chunks:
    """How the sweep is cut into chunks, and the chunks finished so far (by index)."""

    total: int
    chunk_size: int
    runs_per_chunk: int | None = None
    shape: tuple[int, int] | None = None
    file_pattern: str = CHUNK_PATTERN
    done: tuple[ChunkEntry, ...] = ()
    extra: Mapping[str, Any] = dataclasses.field(default_factory=_frozen, compare=False)

    def to_json(self) -> dict:
        out: dict[str, Any] = {**_plain(self.extra), "total": self.total, "chunk_size": self.chunk_size}
        if self.runs_per_chunk is not None:
            out["runs_per_chunk"] = self.runs_per_chunk
        if self.shape is not None:
            out["shape"] = list(self.shape)
        out["file_pattern"] = self.file_pattern
        out["done"] = [c.to_json() for c in self.done]
        return out


@dataclasses.dataclass(frozen=True)
class ReferenceEntry:
    """reference.parquet's SHA-256 and row count."""

    sha256: str
    rows: int
    extra: Mapping[str, Any] = dataclasses.field(default_factory=_frozen, compare=False)

    def to_json(self) -> dict:
        return {**_plain(self.extra), "sha256": self.sha256, "rows": self.rows}


@dataclasses.dataclass(frozen=True)
class ReportEntry:
    """report.html's SHA-256, size and the seconds it took to write."""

    sha256: str
    bytes: int
    seconds: float | None = None
    extra: Mapping[str, Any] = dataclasses.field(default_factory=_frozen, compare=False)

    def to_json(self) -> dict:
        return {**_plain(self.extra), "sha256": self.sha256, "bytes": self.bytes, "seconds": self.seconds}


@dataclasses.dataclass(frozen=True)
class Session:
    """One run of ``apfjax sweep`` on the folder: when it started (and finished, when it
    did), whether it resumed, how many chunks it computed, its timings."""

    started: str | None
    resumed: bool = False
    finished: str | None = None
    chunks_computed: int | None = None
    timings: Mapping[str, Any] | None = None
    extra: Mapping[str, Any] = dataclasses.field(default_factory=_frozen)

    def to_json(self) -> dict:
        out: dict[str, Any] = {"started": self.started, "resumed": self.resumed}
        if self.finished is not None or self.chunks_computed is not None:
            out["finished"] = self.finished
        if self.chunks_computed is not None:
            out["chunks_computed"] = self.chunks_computed
        if self.timings is not None:
            out["timings"] = _plain(self.timings)
        return {**_plain(self.extra), **out}


_KNOWN = ("format", "format_version", "sweep", "fingerprint", "dtype", "complete", "started", "finished", "versions", "devices",
          "scenarios", "grid_points", "runs", "max_steps", "files", "chunks", "sessions", "outputs", "timings", "reference",
          "compile_cache", "execution", "report", "compare_outputs", "analysis_outputs")


@dataclasses.dataclass(frozen=True)
class Manifest:
    """A run folder's manifest (``manifest.json``), validated.

    files: (F,) every file apfjax writes in the folder besides the chunk files, listed
    before it is written. outputs: {file: SHA-256} of a finished sweep's outputs;
    compare_outputs: the same for what ``apfjax compare`` wrote into the folder;
    analysis_outputs: for what ``apfjax sensitivity`` wrote.
    scenarios, grid_points, runs: the sweep's sizes (present in every finished sweep).
    extra: fields of the file this apfjax does not know, written back as they were.
    """

    fingerprint: str
    dtype: str
    complete: bool
    files: tuple[str, ...]
    chunks: Chunks
    sweep: str | None = None
    started: str | None = None
    finished: str | None = None
    versions: Mapping[str, str] = dataclasses.field(default_factory=_frozen)
    devices: tuple[str, ...] = ()
    scenarios: int | None = None
    grid_points: int | None = None
    runs: int | None = None
    max_steps: int | None = None
    sessions: tuple[Session, ...] = ()
    outputs: Mapping[str, str] = dataclasses.field(default_factory=_frozen)
    timings: Mapping[str, Any] = dataclasses.field(default_factory=_frozen)
    reference: ReferenceEntry | None = None
    compile_cache: Mapping[str, Any] | None = None
    execution: Mapping[str, Any] | None = None
    report: ReportEntry | None = None
    compare_outputs: Mapping[str, str] = dataclasses.field(default_factory=_frozen)
    analysis_outputs: Mapping[str, str] = dataclasses.field(default_factory=_frozen)
    extra: Mapping[str, Any] = dataclasses.field(default_factory=_frozen)

    # ------------------------------------------------------------------ reading

    @classmethod
    def from_bytes(cls, raw: bytes, source: str | Path) -> Manifest:
        """The manifest parsed from the bytes of ``manifest.json`` (see :meth:`from_json`);
        a key given twice in one object is damage, not a choice of the last one."""
        try:
            data = json.loads(raw.decode("utf-8"), object_pairs_hook=_unique_keys)
        except _DuplicateKey as exc:
            if f'"{FORMAT}"'.encode() not in raw:
                data = None  # not a manifest of apfjax's at all
            else:
                raise _Reader(str(source)).damaged(exc.key, "given twice (a manifest names each field once)") from None
        except (UnicodeDecodeError, ValueError, RecursionError):
            data = None
        return cls.from_json(data, source)

    @classmethod
    def from_json(cls, data, source: str | Path) -> Manifest:
        """The manifest parsed from ``data`` (the file's JSON value), read from ``source``.

        Raises InputError: *not an apfjax sweep manifest* when the format marker is
        missing, *written by a newer apfjax* for a newer format version, *damaged
        (FIELD: why)* when a field apfjax relies on is wrong."""
        source = str(source)
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise InputError("is not an apfjax sweep manifest, so the folder is not apfjax's; choose another out folder",
                             source=source)
        r = _Reader(source)
        version = data.get("format_version")
        if not _int(version, 1):
            raise r.damaged("format_version", f"must be a positive integer, got {short(version)}")
        if version > FORMAT_VERSION:
            raise InputError(f"was written by a newer apfjax (format {version}; this one reads {FORMAT_VERSION})", source=source)
        fingerprint = r.need(data, "fingerprint", str)
        complete = r.need(data, "complete", bool)
        dtype = r.need(data, "dtype", str)
        if dtype not in DTYPES:
            raise r.damaged("dtype", f"must be one of {', '.join(DTYPES)}, got {short(dtype)}")
        files = r.need(data, "files", list)
        for i, name in enumerate(files):
            if not is_safe_relative(name):
                raise r.damaged(f"files[{i}]", f"not a path inside the folder: {short(name)}")
        sessions = data.get("sessions", [])
        if not isinstance(sessions, list) or not isinstance(data.get("outputs", {}), (dict, type(None))):
            raise r.damaged("sessions", "must be a list (and outputs a table)")
        sizes = {}
        for key in ("scenarios", "grid_points", "runs"):
            value = data.get(key)
            if (value is not None or complete) and not _int(value, 1):
                raise r.damaged(key, f"must be a positive integer, got {short(value)}")
            sizes[key] = value
        if None not in sizes.values() and sizes["runs"] != sizes["grid_points"] * sizes["scenarios"]:
            raise r.damaged("runs", f"must be grid_points x scenarios ({sizes['grid_points']:,} x {sizes['scenarios']:,}), "
                                    f"got {sizes['runs']:,}")
        chunks = _read_chunks(r, r.need(data, "chunks", dict), sizes)
        ref = data.get("reference")
        if ref is not None and not (isinstance(ref, dict) and isinstance(ref.get("sha256"), str)
                                    and _SHA.fullmatch(ref["sha256"]) and _int(ref.get("rows"), 0)):
            raise r.damaged("reference", "must be a record {sha256, rows}")
        report = data.get("report")
        if report is not None and not (isinstance(report, dict) and isinstance(report.get("sha256"), str)
                                       and _SHA.fullmatch(report["sha256"]) and _int(report.get("bytes"), 0)
                                       and (report.get("seconds") is None or _seconds(report["seconds"]))):
            raise r.damaged("report", "must be a record {sha256, bytes, seconds}")
        versions = r.optional(data, "versions", lambda v: isinstance(v, dict) and all(isinstance(x, str) for x in v.values()),
                              "must be a table of version strings")
        devices = r.optional(data, "devices", lambda v: isinstance(v, list) and all(isinstance(x, str) for x in v),
                             "must be a list of names")
        timings = _read_timings(r, data.get("timings"), "timings")
        for key in ("started", "finished", "sweep"):
            r.optional(data, key, lambda v: isinstance(v, str), "must be a string")
        r.optional(data, "max_steps", lambda v: _int(v, 1), "must be a positive integer")
        for key in ("compile_cache", "execution"):
            r.optional(data, key, lambda v: isinstance(v, dict), "must be a table")
        return cls(
            fingerprint=fingerprint, dtype=dtype, complete=complete, files=tuple(files), chunks=chunks,
            sweep=data.get("sweep"), started=data.get("started"), finished=data.get("finished"),
            versions=_frozen(versions), devices=tuple(devices or ()), max_steps=data.get("max_steps"), **sizes,
            sessions=tuple(_read_session(r, i, s) for i, s in enumerate(sessions)),
            outputs=r.checksums(data, "outputs"), timings=_frozen(timings),
            reference=ReferenceEntry(ref["sha256"], ref["rows"], _extra(ref, ("sha256", "rows"))) if ref is not None else None,
            compile_cache=_frozen(data["compile_cache"]) if data.get("compile_cache") is not None else None,
            execution=_frozen(data["execution"]) if data.get("execution") is not None else None,
            report=(ReportEntry(report["sha256"], report["bytes"], report.get("seconds"), _extra(report, ("sha256", "bytes", "seconds")))
                    if report is not None else None),
            compare_outputs=r.checksums(data, "compare_outputs"),
            analysis_outputs=r.checksums(data, "analysis_outputs"),
            extra=_frozen({k: v for k, v in data.items() if k not in _KNOWN}),
        )

    def to_json(self) -> dict:
        """The manifest as manifest.json holds it (unknown fields first, as they were)."""
        out: dict[str, Any] = {**_plain(self.extra), "format": FORMAT, "format_version": FORMAT_VERSION}
        if self.sweep is not None:
            out["sweep"] = self.sweep
        out.update(fingerprint=self.fingerprint, dtype=self.dtype, complete=self.complete, started=self.started)
        if self.finished is not None:
            out["finished"] = self.finished
        out.update(versions=dict(self.versions), devices=list(self.devices), scenarios=self.scenarios,
                   grid_points=self.grid_points, runs=self.runs, max_steps=self.max_steps, files=list(self.files),
                   chunks=self.chunks.to_json(), sessions=[s.to_json() for s in self.sessions],
                   outputs=dict(self.outputs), timings=_plain(self.timings))
        if self.reference is not None:
            out["reference"] = self.reference.to_json()
        for key in ("compile_cache", "execution"):
            if getattr(self, key) is not None:
                out[key] = _plain(getattr(self, key))
        if self.report is not None:
            out["report"] = self.report.to_json()
        if self.compare_outputs:
            out["compare_outputs"] = dict(self.compare_outputs)
        if self.analysis_outputs:
            out["analysis_outputs"] = dict(self.analysis_outputs)
        return out

    # ------------------------------------------------------------------ changes

    def with_files(self, names) -> Manifest:
        """The manifest also listing ``names`` (in order, once each)."""
        return dataclasses.replace(self, files=tuple(dict.fromkeys([*self.files, *names])))

    def without_files(self, names) -> Manifest:
        drop = set(names)
        return dataclasses.replace(self, files=tuple(n for n in self.files if n not in drop))

    def with_done(self, done: Mapping[int, ChunkEntry]) -> Manifest:
        """The manifest recording exactly the chunks of ``done`` ({index: entry}) as finished."""
        return dataclasses.replace(self, chunks=dataclasses.replace(self.chunks, done=tuple(done[i] for i in sorted(done))))

    def with_last_session(self, **changes) -> Manifest:
        """The manifest with its latest session changed (``Session`` fields)."""
        last = dataclasses.replace(self.sessions[-1], **changes)
        return dataclasses.replace(self, sessions=(*self.sessions[:-1], last))

    @property
    def done(self) -> dict[int, ChunkEntry]:
        """{index: entry} of the finished chunks."""
        return {c.index: c for c in self.chunks.done}

    def owns(self, name: str) -> bool:
        """Whether the manifest claims file ``name``: one of its ``files``, or the file of a
        chunk index below ``chunks.total``."""
        m = CHUNK_NAME.fullmatch(name)
        return name in self.files or (m is not None and int(m.group(1)) < self.chunks.total
                                      and CHUNK_PATTERN.format(index=int(m.group(1))) == name)

    @property
    def identity(self) -> tuple:
        """What tells one sweep run into a folder from another: its fingerprint, when it
        started, and the checksums of its sweep file and results."""
        return (self.fingerprint, self.started, self.outputs.get("sweep.toml"), self.outputs.get("results.parquet"))

    def recorded_sha256(self, name: str) -> str | None:
        """The SHA-256 the manifest records for file ``name`` (an output, reference.parquet,
        report.html or a comparison's file), or None."""
        if name == "reference.parquet":
            return self.reference.sha256 if self.reference else None
        if name == "report.html" and self.report is not None:
            return self.report.sha256
        return self.outputs.get(name) or self.compare_outputs.get(name) or self.analysis_outputs.get(name)


class _DuplicateKey(ValueError):
    def __init__(self, key: str):
        super().__init__(key)
        self.key = key


def _unique_keys(pairs: list) -> dict:
    out = {}
    for key, value in pairs:
        if key in out:
            raise _DuplicateKey(key)
        out[key] = value
    return out


def _read_chunks(r: _Reader, chunks: dict, sizes: dict) -> Chunks:
    if not _int(chunks.get("total"), 0) or not _int(chunks.get("chunk_size"), 1):
        raise r.damaged("chunks", "needs integer 'total' >= 0 and 'chunk_size' >= 1")
    total = chunks["total"]
    runs, G, S = sizes["runs"], sizes["grid_points"], sizes["scenarios"]
    if runs is not None and total > runs:  # every chunk holds a run at least
        raise r.damaged("chunks.total", f"must be at most the sweep's {runs:,} runs, got {total:,}")
    done = chunks.get("done")
    if not isinstance(done, list):
        raise r.damaged("chunks.done", "must be a list of chunk records")
    shape = chunks.get("shape")
    if shape is not None and not (isinstance(shape, list) and len(shape) == 2 and all(_int(v, 1) for v in shape)):
        raise r.damaged("chunks.shape", f"must be [grid points, scenarios], got {short(shape)}")
    if shape is not None and runs is not None and total * shape[0] * shape[1] < runs:  # the chunks cover every run
        raise r.damaged("chunks.total", f"{total:,} chunks of at most {shape[0]} x {shape[1]} runs cannot hold the sweep's "
                                        f"{runs:,} runs")
    r.optional(chunks, "runs_per_chunk", lambda v: _int(v, 1), "must be a positive integer", "chunks.runs_per_chunk")
    pattern = chunks.get("file_pattern", CHUNK_PATTERN)
    if pattern != CHUNK_PATTERN:
        raise r.damaged("chunks.file_pattern", f"must be {CHUNK_PATTERN!r}, got {short(pattern)}")
    entries, seen = [], set()
    for i, rec in enumerate(done):
        where = f"chunks.done[{i}]"
        if not isinstance(rec, dict):
            raise r.damaged(where, f"must be a chunk record, got {short(rec)}")
        if not _int(rec.get("index"), 0, total - 1) or rec["index"] in seen:
            raise r.damaged(f"{where}.index", f"must be a new chunk index below {total}, got {short(rec.get('index'))}")
        seen.add(rec["index"])
        r.sha(rec.get("sha256"), f"{where}.sha256")
        if not _int(rec.get("rows"), 0):
            raise r.damaged(f"{where}.rows", "must be an integer >= 0")
        ranges = []
        for key, size in (("grid", G), ("scenarios", S)):
            v = rec.get(key)
            if not (isinstance(v, list) and len(v) == 2 and all(_int(x, 0, size) for x in v) and v[0] <= v[1]):
                raise r.damaged(f"{where}.{key}", "must be [first, end] indices" + (f" within {size:,}" if size else ""))
            ranges.append((v[0], v[1]))
        if rec["rows"] != (ranges[0][1] - ranges[0][0]) * (ranges[1][1] - ranges[1][0]):
            raise r.damaged(f"{where}.rows", f"must be the runs of its grid and scenario ranges, got {rec['rows']:,}")
        entries.append(ChunkEntry(rec["index"], rec["sha256"], rec["rows"], *ranges,
                                  _extra(rec, ("index", "sha256", "rows", "grid", "scenarios"))))
    known = ("total", "chunk_size", "runs_per_chunk", "shape", "file_pattern", "done")
    return Chunks(total, chunks["chunk_size"], chunks.get("runs_per_chunk"), tuple(shape) if shape else None, pattern,
                  tuple(entries), _extra(chunks, known))


def _read_timings(r: _Reader, value, where: str) -> dict:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise r.damaged(where, f"must be a table of seconds (compile_s, kernel_s, ...), got {short(value)}")
    for key, seconds in value.items():
        if not _seconds(seconds):
            raise r.damaged(f"{where}.{key}", f"must be a finite number of seconds, got {short(seconds)}")
    return value


def _read_session(r: _Reader, i: int, s) -> Session:
    where = f"sessions[{i}]"
    if not isinstance(s, dict):
        raise r.damaged(where, f"must be a session record, got {short(s)}")
    for key in ("started", "finished"):
        r.optional(s, key, lambda v: isinstance(v, str), "must be a date", f"{where}.{key}")
    if not isinstance(s.get("resumed", False), bool):
        raise r.damaged(f"{where}.resumed", "must be true or false")
    r.optional(s, "chunks_computed", lambda v: _int(v, 0), "must be an integer >= 0", f"{where}.chunks_computed")
    timings = _read_timings(r, s.get("timings"), f"{where}.timings") if s.get("timings") is not None else None
    known = ("started", "resumed", "finished", "chunks_computed", "timings")
    return Session(s.get("started"), s.get("resumed", False), s.get("finished"), s.get("chunks_computed"),
                   _frozen(timings) if timings is not None else None,
                   _frozen({k: v for k, v in s.items() if k not in known}))
