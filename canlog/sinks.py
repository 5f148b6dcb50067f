"""Write decoded messages as Parquet or CSV: one table per message, or one wide table.

Per-message output: ``-o DIR`` gives ``DIR/<Message>.parquet`` (or ``.csv``); ``-o run.parquet``
gives ``run.<Message>.parquet`` beside it. Columns: ``timestamp`` (s, float64, as in the log),
for J1939 messages ``source_address`` (and ``destination_address`` for PDU1), then one column
per signal in DBC order; J1939 not-available / error values are null. Integer signals
(cantools returns ints for them) keep an integer type, scaled ones are float64.

Wide output: one row every ``period_s`` from the first frame; each signal holds the last value
received at or before that time, null when older than ``max_age_s`` (default 3 cycle times,
the DBC timeout if given) or never seen. Columns are ``<Message>.<Signal>``.

pyarrow is imported only here, when a file is written.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from canlog.decoded import MessageChunk
from canlog.pipeline import ChunkResult, Decoder, Sink, gap_limit_s

FLUSH_CELLS = 2_000_000
"""Buffered values (rows x columns) per message before a row group is written."""
TOTAL_CELLS = 12_000_000
"""Buffered values over all messages before the largest buffer is flushed (memory bound)."""


def _pa():
    import pyarrow as pa

    return pa


def _arrow_type(dtype: np.dtype):
    pa = _pa()
    if dtype.kind == "O":  # exact integers wider than 64 bits (see vdecode)
        return pa.decimal128(38, 0)
    return pa.from_numpy_dtype(dtype)


def _arrow_array(values: np.ndarray, valid):
    """Arrow array of ``values``, null where ``valid`` is False.

    Numeric columns are wrapped without a copy: the data buffer is the numpy array and the
    validity bitmap is ``valid`` packed to bits (~15x faster than ``pa.array(mask=...)``).
    """
    pa = _pa()
    if values.dtype.kind in "iuf" and values.dtype.isnative:
        values = np.ascontiguousarray(values)
        typ = pa.from_numpy_dtype(values.dtype)
        if valid is None:
            return pa.Array.from_buffers(typ, values.shape[0], [None, pa.py_buffer(values)], 0)
        nulls = int(values.shape[0] - np.count_nonzero(valid))
        bitmap = pa.py_buffer(np.packbits(valid, bitorder="little")) if nulls else None
        return pa.Array.from_buffers(
            typ, values.shape[0], [bitmap, pa.py_buffer(values)], null_count=nulls
        )
    mask = None if valid is None else ~valid
    if values.dtype.kind == "O":
        from decimal import Decimal

        items = [
            None if (mask is not None and mask[i]) else Decimal(int(v))
            for i, v in enumerate(values.tolist())
        ]
        return pa.array(items, type=pa.decimal128(38, 0))
    return pa.array(values, type=pa.from_numpy_dtype(values.dtype), mask=mask)


def parquet_encodings(schema, use_dictionary: bool = False) -> dict:
    """Parquet encodings: floats BYTE_STREAM_SPLIT, integers DELTA_BINARY_PACKED.

    Both are standard Parquet encodings every current reader knows (pyarrow, polars, DuckDB,
    Spark). Dictionary encoding was the slowest part of writing: pyarrow hashes every value,
    while delta packing and byte-stream splitting are a pass each; on the benchmark logs they
    write the same data 35-40 % faster in files no bigger (smooth real signals delta-pack
    better still). ``use_dictionary=True`` dictionary-encodes the integer columns instead
    (smallest files for a few distinct values, e.g. 2-bit states).
    """
    pa = _pa()
    floats = [f.name for f in schema if pa.types.is_floating(f.type)]
    ints = [f.name for f in schema if pa.types.is_integer(f.type)]
    encoding = {c: "BYTE_STREAM_SPLIT" for c in floats}
    if use_dictionary:
        others = [f.name for f in schema if not pa.types.is_floating(f.type)]
        return {"use_dictionary": others, "column_encoding": encoding or None}
    encoding.update({c: "DELTA_BINARY_PACKED" for c in ints})
    return {"use_dictionary": False, "column_encoding": encoding or None}


def output_paths(out: str | Path, fmt: str | None, wide: bool) -> tuple[str, Path]:
    """(format, base path) from ``-o``; a suffix ``.parquet``/``.csv`` decides the format."""
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix in (".parquet", ".csv"):
        got = suffix[1:]
        if fmt is not None and fmt != got:
            raise ValueError(f"-o {out} is .{got} but --format {fmt} was given")
        return got, out
    if wide:
        raise ValueError(f"--wide writes one file: give -o NAME.parquet or NAME.csv, not {out}")
    return fmt or "parquet", out


class MessageFilesSink(Sink):
    """One Parquet/CSV file per message, written in row groups as chunks arrive."""

    def __init__(
        self,
        out: str | Path,
        fmt: str = "parquet",
        compression: str | None = "zstd",
        use_dictionary: bool = False,
        background: bool = True,
    ) -> None:
        if fmt not in ("parquet", "csv"):
            raise ValueError(f"format {fmt!r}: use parquet or csv")
        self.out = Path(out)
        self.fmt = fmt
        self.compression = compression
        self.use_dictionary = use_dictionary
        self.bg = [_Background(f"logdecode-writer{i}") for i in range(2)] if background else None
        self.lanes: dict[str, int] = {}
        self.writers: dict[str, object] = {}
        self.buffers: dict[str, list[MessageChunk]] = {}
        self.cells: dict[str, int] = {}
        self.paths: dict[str, Path] = {}
        self.schemas: dict[str, object] = {}
        self.decoder: Decoder | None = None

    def open(self, decoder: Decoder) -> None:
        self.decoder = decoder
        if self.out.suffix.lower() in (".parquet", ".csv"):
            self.out.parent.mkdir(parents=True, exist_ok=True)
        else:
            self.out.mkdir(parents=True, exist_ok=True)

    def path_for(self, name: str) -> Path:
        if self.out.suffix.lower() in (".parquet", ".csv"):
            return self.out.with_name(f"{self.out.stem}.{name}{self.out.suffix}")
        return self.out / f"{name}.{self.fmt}"

    def write(self, result: ChunkResult) -> None:
        for name, chunk in result.messages.items():
            self.buffers.setdefault(name, []).append(chunk)
            ncols = len(chunk.columns) + 3
            self.cells[name] = self.cells.get(name, 0) + len(chunk) * ncols
            if self.cells[name] >= FLUSH_CELLS:
                self._flush(name)
        while sum(self.cells.values()) > TOTAL_CELLS:
            self._flush(max(self.cells, key=self.cells.get))

    def _table(self, name: str, chunks: list[MessageChunk]):
        """One Arrow table (one row group) of the buffered chunks of a message.

        Columns are chunked arrays over the decoded chunks' own numpy buffers: nothing is
        concatenated (a copy of every value, on the thread that feeds the writers)."""
        pa = _pa()
        dec = next(d for d in self.decoder.decoders if d.name == name)
        arrays, fields = [], []

        def add(col: str, parts: list, meta: dict | None = None):
            got = [_arrow_array(values, valid) for values, valid in parts]
            arrays.append(got[0] if len(got) == 1 else pa.chunked_array(got, got[0].type))
            fields.append(pa.field(col, got[0].type, nullable=True, metadata=meta))

        add("timestamp", [(c.timestamp_s, None) for c in chunks], {"unit": "s"})
        if chunks[0].source_address is not None:
            add("source_address", [(c.source_address, None) for c in chunks])
        if chunks[0].destination_address is not None:
            add("destination_address", [(c.destination_address, None) for c in chunks])
        for sd in dec.signals:
            meta = {"unit": sd.unit} if sd.unit else None
            add(sd.name, [c.columns[sd.name] for c in chunks], meta)
        return pa.Table.from_arrays(arrays, schema=pa.schema(fields))

    def _flush(self, name: str) -> None:
        chunks = self.buffers.pop(name, [])
        self.cells.pop(name, None)
        if not chunks:
            return
        table = self._table(name, chunks)
        writer = self.writers.get(name)
        if writer is None:
            path = self.path_for(name)
            self.paths[name] = path
            if self.fmt == "parquet":
                import pyarrow.parquet as pq

                writer = pq.ParquetWriter(
                    str(path),
                    table.schema,
                    compression=self.compression,
                    **parquet_encodings(table.schema, self.use_dictionary),
                )
            else:
                import pyarrow.csv as pcsv

                writer = pcsv.CSVWriter(str(path), table.schema)
            self.writers[name] = writer
        if self.bg is not None:
            # a message always goes to the same thread, so its row groups stay in order
            lane = self.lanes.setdefault(name, len(self.lanes) % len(self.bg))
            self.bg[lane].submit(writer.write_table, table)
        else:
            writer.write_table(table)

    def close(self) -> list[str]:
        for name in list(self.buffers):
            self._flush(name)
        if self.bg is not None:
            for bg in self.bg:
                bg.close()
        for w in self.writers.values():
            w.close()
        return [str(self.paths[n]) for n in self.writers]


class _Background:
    """A writer thread (pyarrow encodes and compresses without the GIL), bounded queue.

    At most ``depth`` tables wait, so memory stays bounded when the disk is slower than the
    decoder; an error in the thread is raised on the next submit or at close.
    """

    def __init__(self, name: str = "logdecode-writer", depth: int = 3) -> None:
        from concurrent.futures import ThreadPoolExecutor

        self.pool = ThreadPoolExecutor(1, thread_name_prefix=name)
        self.pending: list = []
        self.depth = depth

    def submit(self, fn, *args) -> None:
        self.pending.append(self.pool.submit(fn, *args))
        while len(self.pending) > self.depth:
            self.pending.pop(0).result()

    def close(self) -> None:
        try:
            for f in self.pending:
                f.result()
        finally:
            self.pending = []
            self.pool.shutdown(wait=True)


class WideSink(Sink):
    """One time-aligned table: last value per signal on a fixed time grid (streamed)."""

    def __init__(
        self,
        out: str | Path,
        fmt: str = "parquet",
        period_s: float = 0.1,
        max_age_s: float | None = None,
        compression: str | None = "zstd",
    ) -> None:
        if not (period_s > 0 and math.isfinite(period_s)):
            raise ValueError(f"period_s={period_s}: must be a positive number of seconds")
        if max_age_s is not None and not max_age_s > 0:
            raise ValueError(f"max_age_s={max_age_s}: must be positive")
        self.out = Path(out)
        self.fmt = fmt
        self.period_s = period_s
        self.max_age_s = max_age_s
        self.compression = compression
        self.writer = None
        self.t0: float | None = None
        self.next_k = 0
        self.t_max = -math.inf
        self.last: dict[str, tuple[float, dict]] = {}

    def open(self, decoder: Decoder) -> None:
        self.decoder = decoder
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self.messages = [d for d in decoder.decoders if d.name in decoder.selected]
        self.age = {}
        for d in self.messages:
            limit = self.max_age_s if self.max_age_s is not None else gap_limit_s(d.msg)
            self.age[d.name] = limit if limit is not None else math.inf

    def write(self, result: ChunkResult) -> None:
        chunks = result.messages
        if not chunks:
            return
        first = min(float(c.timestamp_s[0]) for c in chunks.values())
        if self.t0 is None:
            self.t0 = first
        t_max = max(float(c.timestamp_s.max()) for c in chunks.values())
        self.t_max = max(self.t_max, t_max)
        k_end = math.floor((self.t_max - self.t0) / self.period_s)
        grid = None
        if k_end >= self.next_k:
            grid = self.t0 + np.arange(self.next_k, k_end + 1) * self.period_s
        columns = {}
        for d in self.messages:
            chunk = chunks.get(d.name)
            if grid is not None:
                columns.update(self._sample(d, chunk, grid))
            if chunk is not None and len(chunk):
                order = np.argsort(chunk.timestamp_s, kind="stable")
                i = int(order[-1])
                self.last[d.name] = (
                    float(chunk.timestamp_s[i]),
                    {
                        s: (v[i], True if ok is None else bool(ok[i]))
                        for s, (v, ok) in chunk.columns.items()
                    },
                )
        if grid is not None:
            self._emit(grid, columns)
            self.next_k = k_end + 1

    def _sample(self, d, chunk: MessageChunk | None, grid: np.ndarray) -> dict:
        out = {}
        prev = self.last.get(d.name)
        limit = self.age[d.name]
        if chunk is not None and len(chunk):
            ts = chunk.timestamp_s
            order = None
            if ts.shape[0] > 1 and (np.diff(ts) < 0).any():
                order = np.argsort(ts, kind="stable")
                ts = ts[order]
            pos = np.searchsorted(ts, grid, side="right") - 1
            use_prev = pos < 0
            src_ts = np.where(use_prev, prev[0] if prev else -np.inf, ts[np.maximum(pos, 0)])
            fresh = (grid - src_ts) <= limit
            for sd in d.signals:
                vals, ok = chunk.columns[sd.name]
                if order is not None:
                    vals = vals[order]
                    ok = None if ok is None else ok[order]
                got = vals[np.maximum(pos, 0)]
                valid = fresh.copy() if ok is None else fresh & ok[np.maximum(pos, 0)]
                if use_prev.any():
                    if prev is not None:
                        pv, pok = prev[1][sd.name]
                        got = got.copy()
                        got[use_prev] = pv
                        valid[use_prev] &= pok
                    else:
                        valid[use_prev] = False
                out[f"{d.name}.{sd.name}"] = (got, valid)
        else:
            for sd in d.signals:
                n = grid.shape[0]
                if prev is None:
                    out[f"{d.name}.{sd.name}"] = (np.zeros(n, sd.dtype), np.zeros(n, bool))
                else:
                    pv, pok = prev[1][sd.name]
                    fresh = (grid - prev[0]) <= limit
                    out[f"{d.name}.{sd.name}"] = (np.full(n, pv, sd.dtype), fresh & pok)
        return out

    def _emit(self, grid: np.ndarray, columns: dict) -> None:
        pa = _pa()
        arrays = [pa.array(grid)]
        fields = [pa.field("timestamp", pa.float64(), metadata={"unit": "s"})]
        for d in self.messages:
            for sd in d.signals:
                vals, valid = columns[f"{d.name}.{sd.name}"]
                vals = vals.astype(sd.dtype, copy=False)
                arrays.append(_arrow_array(vals, valid))
                meta = {"unit": sd.unit} if sd.unit else None
                fields.append(pa.field(f"{d.name}.{sd.name}", arrays[-1].type, metadata=meta))
        table = pa.Table.from_arrays(arrays, schema=pa.schema(fields))
        if self.writer is None:
            if self.fmt == "parquet":
                import pyarrow.parquet as pq

                self.writer = pq.ParquetWriter(
                    str(self.out),
                    table.schema,
                    compression=self.compression,
                    **parquet_encodings(table.schema),
                )
            else:
                import pyarrow.csv as pcsv

                self.writer = pcsv.CSVWriter(str(self.out), table.schema)
        self.writer.write_table(table)

    def close(self) -> list[str]:
        if self.writer is None:
            return []
        self.writer.close()
        return [str(self.out)]
