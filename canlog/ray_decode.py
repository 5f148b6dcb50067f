"""``ecoshift decode --ray LOG... | DIR``: many logs decoded in parallel, one Ray task per file.

Each task runs the serial decoder (:func:`canlog.pipeline.decode_logs`) on one file with one
decoding thread, into the serial :class:`canlog.sinks.MessageFilesSink`, so a file's tables are
exactly what ``ecoshift decode FILE -o DIR`` writes, and memory per worker stays bounded by
``--chunk-mb`` whatever the file size (sinks flush row groups). The outputs form one dataset
partitioned by message and file (Hive style, readable with ``pyarrow.dataset``)::

    OUT/<Message>/file=<log file name>/part-0.parquet     (or .csv with --format csv)

and the per-file summaries are merged into one (:func:`merge_summaries`): counts add up,
first/last times are those of the first/last file (file order, as in the serial decoder), the
largest gap is the largest within any file. Files are
independent drives here, so a gap or a J1939 BAM transfer across the end of one file and the
start of the next is not joined (the serial decoder, which reads files as one stream, would).

OUT must be a directory every Ray node can write (local disk for the embedded Ray, a shared
file system on a cluster); see docs/scale.md.
"""

from __future__ import annotations

import dataclasses
import shutil
import sys
import time
from collections import Counter
from pathlib import Path

from canlog import pipeline, sinks, sources
from canlog.summary import MAX_BAD_KEPT, DecodeSummary, MessageStats

STAGING = ".staging"
"""Per-file scratch directory under OUT while a task writes; renamed into the dataset at the end."""


def expand_inputs(items: list[str]) -> list[str]:
    """Log files from the arguments: files as given, directories searched recursively for
    every supported suffix (sorted). A directory without logs is an error naming it."""
    out: list[str] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            found = []
            for f in sorted(p.rglob("*")):
                if not f.is_file() or STAGING in f.parts:
                    continue
                try:
                    sources.detect_format(f)
                except sources.LogFormatError:
                    continue
                found.append(str(f))
            if not found:
                known = ", ".join(sorted(sources.FORMATS))
                raise FileNotFoundError(f"{p}: no log files ({known}, optionally .gz) in it")
            out.extend(found)
        else:
            sources.detect_format(p)
            if not p.is_file():
                raise FileNotFoundError(f"{p}: no such log file")
            out.append(str(p))
    return out


def partition_keys(paths: list[str]) -> list[str]:
    """A unique, file-system-safe partition value per file: its name (``-2``... on clashes)."""
    keys: list[str] = []
    seen: Counter = Counter()
    for p in paths:
        base = Path(p).name.replace("=", "_")
        seen[base] += 1
        keys.append(base if seen[base] == 1 else f"{base}-{seen[base]}")
    return keys


def decode_one(
    path: str,
    key: str,
    dbc: str,
    out: str | None,
    fmt: str,
    compression: str | None,
    use_dictionary: bool,
    options: pipeline.DecodeOptions,
) -> DecodeSummary:
    """One file through the serial decoder; its tables become the ``file=<key>`` partitions."""
    opts = dataclasses.replace(options, workers=1, progress=False)
    if out is None:
        return pipeline.decode_logs([path], dbc, [], opts)
    root = Path(out)
    stage = root / STAGING / key
    if stage.exists():
        shutil.rmtree(stage)
    sink = sinks.MessageFilesSink(stage, fmt, compression, use_dictionary=use_dictionary)
    summary = pipeline.decode_logs([path], dbc, [sink], opts)
    moved = []
    for written in summary.outputs:
        src = Path(written)
        dest_dir = root / src.stem / f"file={key}"
        dest_dir.mkdir(parents=True, exist_ok=True)
        dest = dest_dir / f"part-0{src.suffix}"
        src.replace(dest)
        moved.append(str(dest))
    shutil.rmtree(stage, ignore_errors=True)
    summary.outputs = moved
    return summary


def _merge_message(into: MessageStats, m: MessageStats) -> None:
    into.frames += m.frames
    into.decoded += m.decoded
    into.wrong_length.update(m.wrong_length)
    into.late += m.late
    into.backwards += m.backwards
    into.source_addresses.update(m.source_addresses)
    for sig, counts in m.nulls.items():
        into.nulls.setdefault(sig, Counter()).update(counts)
    if into.first_s is None:  # first and last in file order, as the serial decoder has them
        into.first_s = m.first_s
    if m.last_s is not None:
        into.last_s = m.last_s
    if m.max_gap_s > into.max_gap_s:
        into.max_gap_s, into.max_gap_at_s = m.max_gap_s, m.max_gap_at_s


def merge_summaries(parts: list[DecodeSummary], elapsed_s: float) -> DecodeSummary:
    """One summary of independently decoded files (in the order of ``parts``)."""
    first = parts[0]
    merged = DecodeSummary(dbc=first.dbc, match_mode=first.match_mode)
    merged.messages = {
        name: dataclasses.replace(
            m,
            frames=0,
            decoded=0,
            wrong_length=Counter(),
            first_s=None,
            last_s=None,
            max_gap_s=0.0,
            max_gap_at_s=None,
            late=0,
            backwards=0,
            source_addresses=Counter(),
            nulls={},
        )
        for name, m in first.messages.items()
    }
    merged.skipped_messages = dict(first.skipped_messages)
    for part in parts:
        merged.files.extend(part.files)
        merged.frames += part.frames
        merged.other_channel_frames += part.other_channel_frames
        merged.remote_frames += part.remote_frames
        merged.error_frames += part.error_frames
        merged.unknown.update(part.unknown)
        merged.unsupported.update(part.unsupported)
        merged.channels.update(part.channels)
        merged.transport_completed.update(part.transport_completed)
        merged.transport_aborted.update(part.transport_aborted)
        merged.bad_count += part.bad_count
        merged.bad.extend(part.bad[: max(MAX_BAD_KEPT - len(merged.bad), 0)])
        merged.outputs.extend(part.outputs)
        for note in part.notes:
            if note not in merged.notes:
                merged.notes.append(note)
        for name, m in part.messages.items():
            _merge_message(merged.messages[name], m)
    if len(parts) > 1:
        merged.notes.append(
            f"--ray: {len(parts)} files decoded independently (gaps and BAM transfers across "
            "file boundaries are not joined)"
        )
    merged.elapsed_s = elapsed_s
    return merged


def decode_ray(
    ray,
    paths: list[str],
    dbc: str,
    out: str | None,
    fmt: str,
    compression: str | None,
    use_dictionary: bool,
    options: pipeline.DecodeOptions,
    progress: bool = True,
) -> DecodeSummary:
    """Decode ``paths`` as Ray tasks on the connected Ray and merge their summaries."""
    from ecoshift.scale.runtime import gather, unwrap_task_error

    start = time.perf_counter()
    keys = partition_keys(paths)
    task = ray.remote(num_cpus=1, max_retries=1)(decode_one)
    opts_ref = ray.put(options)
    refs = [
        task.remote(p, k, dbc, out, fmt, compression, use_dictionary, opts_ref)
        for p, k in zip(paths, keys)
    ]
    try:
        parts = gather(ray, refs, "decode", progress)
    except Exception as exc:
        for ref in refs:
            ray.cancel(ref)
        raise unwrap_task_error(exc) from None
    if out is not None:
        shutil.rmtree(Path(out) / STAGING, ignore_errors=True)
    return merge_summaries(parts, time.perf_counter() - start)


def main(args, options: pipeline.DecodeOptions) -> int:
    """``decode_main``'s ``--ray`` path; exit codes as the serial ``decode``'s."""
    from controller import layout

    try:
        summary = run(args, options)
    except (ValueError, FileNotFoundError, RuntimeError, layout.LayoutError) as exc:
        print(f"ecoshift decode: error: {exc}", file=sys.stderr)
        return 2
    if not args.quiet:
        print(summary.render())
    if args.summary_json:
        summary.write_json(args.summary_json)
    if args.strict:
        wrong = sum(sum(m.wrong_length.values()) for m in summary.messages.values())
        if summary.bad_count or summary.unknown_frames or wrong or summary.unsupported:
            return 1
    return 0


def run(args, options: pipeline.DecodeOptions) -> DecodeSummary:
    """Check the arguments, connect (or start Ray), decode, merge."""
    from controller import layout
    from ecoshift.scale.runtime import ray_session

    if args.wide:
        raise ValueError("--ray writes a dataset per message; --wide is serial only")
    fmt = args.format or "parquet"
    if args.output and Path(args.output).suffix.lower() in (".parquet", ".csv"):
        raise ValueError(f"--ray: -o must be a directory (the dataset root), not {args.output}")
    paths = expand_inputs(args.logs)
    dbc = str(Path(args.dbc or layout.default_dbc_path()).resolve())
    layout.load_database(dbc, strict=False)  # a bad DBC fails here, not in every task
    out = str(Path(args.output).resolve()) if args.output else None
    comp = None if args.compression == "none" else args.compression
    progress = options.progress if options.progress is not None else sys.stderr.isatty()
    with ray_session(args.address, args.num_cpus) as ray:
        return decode_ray(ray, paths, dbc, out, fmt, comp, args.dictionary, options, progress)
