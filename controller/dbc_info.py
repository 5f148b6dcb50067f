"""``ecoshift dbc``: the DBC's messages with their J1939 IDs, rates and timeouts.

``--markdown`` prints the message table of docs/can.md; a test checks that the doc and the DBC
agree, so the table cannot drift from the file it documents.
"""

from __future__ import annotations

import argparse

from controller import j1939
from controller.layout import MessageLayout, compile_database, default_dbc_path, load_database


def _receivers(db, name: str) -> str:
    msg = db.get_message_by_name(name)
    names = sorted({r for s in msg.signals for r in s.receivers} - {"Vector__XXX"})
    return ", ".join(names) or "(loggers)"


def rows(path=None) -> list[dict]:
    db = load_database(path)
    layouts, _ = compile_database(db)
    out = []
    for m in layouts:
        out.append(_row(db, m))
    return out


def _row(db, m: MessageLayout) -> dict:
    msg = db.get_message_by_name(m.name)
    da = j1939.destination_address(m.frame_id) if m.j1939 else None
    return {
        "name": m.name,
        "id": f"0x{m.frame_id:08X}",
        "pgn": f"{m.pgn} (0x{m.pgn:04X})" if m.j1939 else "-",
        "priority": j1939.priority_of(m.frame_id) if m.j1939 else "-",
        "sa": f"0x{m.source_address:02X}" if m.j1939 else "-",
        "da": "global" if da is None else f"0x{da:02X}",
        "sender": ", ".join(m.senders),
        "receivers": _receivers(db, m.name),
        "length": m.length,
        "cycle_ms": m.cycle_time_ms,
        "timeout_ms": m.timeout_ms,
        "meaning": (msg.comment or "").split(". ")[0].rstrip("."),
    }


def markdown_table(path=None) -> str:
    head = (
        "| message | ID | PGN | prio | SA | DA | sender | receivers | bytes | rate ms "
        "| timeout ms | meaning |"
    )
    sep = "|---|---|---|---|---|---|---|---|---|---|---|---|"
    lines = [head, sep]
    for r in rows(path):
        lines.append(
            f"| {r['name']} | {r['id']} | {r['pgn']} | {r['priority']} | {r['sa']} | {r['da']} | "
            f"{r['sender']} | {r['receivers']} | {r['length']} | {r['cycle_ms']} | "
            f"{r['timeout_ms']} | {r['meaning']} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="ecoshift dbc", description=__doc__.splitlines()[0].replace("``", "")
    )
    p.add_argument("--dbc", default=None, help=f"DBC file (default {default_dbc_path()})")
    p.add_argument("--markdown", action="store_true", help="print the docs/can.md message table")
    args = p.parse_args(argv)
    if args.markdown:
        print(markdown_table(args.dbc))
        return 0
    table = rows(args.dbc)  # load (and fail) before printing anything
    print(
        f"{'message':<13} {'ID':<11} {'PGN':<15} {'SA':<5} {'DA':<7} {'rate':>6} "
        f"{'timeout':>8}  sender"
    )
    for r in table:
        print(
            f"{r['name']:<13} {r['id']:<11} {r['pgn']:<15} {r['sa']:<5} {r['da']:<7} "
            f"{r['cycle_ms']!s:>6} {r['timeout_ms']!s:>8}  {r['sender']}"
        )
    return 0
