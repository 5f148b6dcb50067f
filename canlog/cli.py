"""``ecoshift decode`` and ``ecoshift plot`` (entries ``decode_main`` / ``plot_main``).

Exit codes: 0 done (bad records and unknown IDs are reported, not fatal, unless
``--strict``), 1 nothing at all decoded (unless ``--allow-empty``) or ``--strict`` and something
was not decoded, 2 bad arguments or an unreadable file (the message names it).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from canlog import matching
from controller import layout


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "logs",
        nargs="+",
        metavar="LOG",
        help="candump .log, .asc, .blf, .trc, .csv (or .gz of each); several files "
        "are decoded as one stream in the order given",
    )
    p.add_argument(
        "--dbc", default=None, help="DBC file (any DBC, J1939 or not); default: the ecoshift DBC"
    )
    p.add_argument(
        "--strict-dbc",
        action="store_true",
        help="refuse a DBC that loads only by ignoring entries CANdb++ accepts (VAL_ of "
        "undefined signals, DLC-0 pseudo-messages such as VECTOR__INDEPENDENT_SIG_MSG); by "
        "default they are ignored with a one-line warning",
    )
    p.add_argument(
        "--match",
        choices=matching.MATCH_MODES,
        default=None,
        help="pgn: J1939 messages by PGN, any source address (default for J1939 "
        "DBCs); pgn-sa: PGN and source address; id: exact CAN IDs (default "
        "otherwise, cantools' behaviour)",
    )
    p.add_argument(
        "--channel",
        default=None,
        help="only frames of this interface/channel (e.g. can0; BLF/ASC/TRC: 0, 1, ...)",
    )
    p.add_argument(
        "--asc-absolute",
        action="store_true",
        help="ASC: absolute timestamps from the header date (default: relative, as python-can)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=2,
        help="decoding threads (default 2; numpy runs them in parallel; 1 decodes inline)",
    )
    p.add_argument("--chunk-mb", type=int, default=16, help="chunk size in MB (memory bound)")
    prog = p.add_mutually_exclusive_group()
    prog.add_argument(
        "--progress",
        dest="progress",
        action="store_true",
        default=None,
        help="always show a progress bar (default: inputs over 64 MB on a tty)",
    )
    prog.add_argument("--no-progress", dest="progress", action="store_false")


def _options(args, messages=None):
    from canlog.pipeline import DecodeOptions

    return DecodeOptions(
        match=args.match,
        messages=messages,
        chunk_bytes=max(args.chunk_mb, 1) << 20,
        workers=args.workers,
        accept_long_frames=getattr(args, "accept_long_frames", False),
        asc_absolute=args.asc_absolute,
        progress=args.progress,
        channel=args.channel,
        strict_dbc=args.strict_dbc,
    )


def _load_dbc(args, prog: str):
    """Load ``--dbc`` (tolerant unless --strict-dbc); warn in one line about what was ignored."""
    from canlog import dbcload

    path = args.dbc or layout.default_dbc_path()
    db = dbcload.compile_file(path, strict=args.strict_dbc)
    report = db.report
    if report:
        print(
            f"{prog}: warning: {path}: ignored {report.describe()} (--strict-dbc refuses this)",
            file=sys.stderr,
        )
    return path, db, report


def decode_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ecoshift decode",
        description="Decode CAN logs with a DBC into Parquet/CSV tables and print a summary "
        "(counts, rates, gaps, unknown IDs, bad lines). J1939 not-available and "
        "error values become null.",
    )
    _common(p)
    p.add_argument(
        "-o",
        "--output",
        default=None,
        help="DIR -> DIR/<Message>.parquet; NAME.parquet|NAME.csv -> "
        "NAME.<Message>.parquet|csv; with --wide: the one file. Omit for the "
        "summary only",
    )
    p.add_argument(
        "--format",
        choices=("parquet", "csv"),
        default=None,
        help="file format when -o is a directory (default parquet)",
    )
    p.add_argument(
        "--wide",
        action="store_true",
        help="one time-aligned table: a row every --period seconds, each signal's "
        "last value (null when older than --max-age)",
    )
    p.add_argument("--period", type=float, default=0.1, help="wide: row period in s (0.1)")
    p.add_argument(
        "--max-age",
        type=float,
        default=None,
        help="wide: seconds a value stays valid (default: the DBC timeout, else 3 "
        "cycle times, else forever)",
    )
    p.add_argument(
        "--messages",
        default=None,
        help="comma-separated message names to decode (others are only counted)",
    )
    p.add_argument(
        "--accept-long-frames",
        action="store_true",
        help="decode frames longer than the DBC length from their first bytes "
        "(cantools' allow_excess); they are still counted",
    )
    p.add_argument(
        "--compression",
        default="zstd",
        choices=("zstd", "snappy", "lz4", "gzip", "brotli", "none"),
        help="Parquet compression (default zstd)",
    )
    dic = p.add_mutually_exclusive_group()
    dic.add_argument(
        "--dictionary",
        dest="dictionary",
        action="store_true",
        default=False,
        help="Parquet integer columns dictionary-encoded: slower to write, smaller files when "
        "signals take few values (default: delta-packed integers, byte-split floats)",
    )
    dic.add_argument(
        "--no-dictionary",
        dest="dictionary",
        action="store_false",
        help="the default (kept for old command lines)",
    )
    p.add_argument("--summary-json", default=None, help="also write the summary as JSON here")
    p.add_argument(
        "--strict",
        action="store_true",
        help="exit 1 if any bad record, unknown ID or wrong-length frame was seen",
    )
    p.add_argument(
        "--allow-empty",
        action="store_true",
        help="exit 0 even when no frame at all was decoded (default: exit 1, it usually means "
        "a wrong DBC or a file that is not a CAN log)",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="do not print the summary")
    g = p.add_argument_group("Ray (pip install -e '.[scale]'; docs/scale.md)")
    g.add_argument(
        "--ray",
        action="store_true",
        help="one Ray task per file (LOG may be a directory); -o DIR gets the dataset "
        "DIR/<Message>/file=<log>/part-0.parquet (canlog.ray_decode)",
    )
    g.add_argument(
        "--address",
        default=None,
        help="Ray cluster to join; default: $RAY_ADDRESS, else an embedded Ray on 127.0.0.1",
    )
    g.add_argument("--num-cpus", type=int, default=None, metavar="N", help="embedded Ray's CPUs")
    return p


def decode_main(argv: list[str] | None = None) -> int:
    args = decode_parser().parse_args(argv)
    from canlog import pipeline, sinks, sources

    pipeline.tune_malloc()
    messages = (
        tuple(m.strip() for m in args.messages.split(",") if m.strip()) if args.messages else None
    )
    if args.ray:
        from canlog import ray_decode

        return ray_decode.main(args, _options(args, messages))
    try:
        dbc, db, report = _load_dbc(args, "ecoshift decode")
        out_sinks = []
        if args.output:
            fmt, base = sinks.output_paths(args.output, args.format, args.wide)
            comp = None if args.compression == "none" else args.compression
            if args.wide:
                out_sinks.append(sinks.WideSink(base, fmt, args.period, args.max_age, comp))
            else:
                out_sinks.append(
                    sinks.MessageFilesSink(base, fmt, comp, use_dictionary=args.dictionary)
                )
        elif args.wide:
            raise ValueError("--wide needs -o NAME.parquet or NAME.csv")
        summary = pipeline.decode_logs(args.logs, db, out_sinks, _options(args, messages))
        summary.dbc = str(dbc)
        summary.dbc_ignored = report or None
    except (ValueError, FileNotFoundError, sources.LogFormatError, layout.LayoutError) as exc:
        print(f"ecoshift decode: error: {exc}", file=sys.stderr)
        return 2
    if not args.quiet:
        print(summary.render())
    if args.summary_json:
        summary.write_json(args.summary_json)
    if summary.decoded_frames == 0 and not args.allow_empty:
        print(
            f"ecoshift decode: error: nothing decoded ({summary.frames} frames, "
            f"{summary.bad_count} bad records, {summary.unknown_frames} with unknown IDs); "
            "--allow-empty accepts this",
            file=sys.stderr,
        )
        return 1
    if args.strict:
        wrong = sum(sum(m.wrong_length.values()) for m in summary.messages.values())
        if summary.bad_count or summary.unknown_frames or wrong or summary.unsupported:
            return 1
    return 0


def plot_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ecoshift plot",
        description="Plot decoded signals of a CAN log as a PNG time series (units on the axes; "
        "J1939 not-available values are gaps).",
    )
    _common(p)
    p.add_argument(
        "--signal",
        "-s",
        action="append",
        required=True,
        metavar="NAME",
        help="Signal or Message.Signal; repeat for several (or comma-separate)",
    )
    p.add_argument("-o", "--output", required=True, help="PNG file to write")
    p.add_argument(
        "--overlay", action="store_true", help="one panel per unit instead of one per signal"
    )
    p.add_argument("--start", type=float, default=None, help="from this many s after the start")
    p.add_argument("--end", type=float, default=None, help="up to this many s after the start")
    p.add_argument("--title", default=None)
    return p


def plot_main(argv: list[str] | None = None) -> int:
    args = plot_parser().parse_args(argv)
    from canlog import pipeline, plot, sources

    pipeline.tune_malloc()
    names = [n.strip() for s in args.signal for n in s.split(",") if n.strip()]
    try:
        _, db, _ = _load_dbc(args, "ecoshift plot")
        probe = pipeline.Decoder(db, pipeline.DecodeOptions(match=args.match))
        refs = plot.resolve_signals(names, probe.decoders)
        messages = tuple(sorted({r.message for r in refs}))
        sink = pipeline.MemorySink()
        summary = pipeline.decode_logs(args.logs, db, [sink], _options(args, messages))
        out = plot.plot_signals(
            sink.tables(),
            refs,
            args.output,
            args.overlay,
            args.start,
            args.end,
            args.title or ", ".join(Path(p).name for p in args.logs),
        )
    except (ValueError, FileNotFoundError, sources.LogFormatError, layout.LayoutError) as exc:
        print(f"ecoshift plot: error: {exc}", file=sys.stderr)
        return 2
    print(
        f"wrote {out} ({', '.join(r.label for r in refs)}; {summary.frames} frames read, "
        f"{summary.bad_count} bad records)"
    )
    return 0


if __name__ == "__main__":  # pragma: no cover - manual use: python -m canlog.cli
    sys.exit(decode_main())
