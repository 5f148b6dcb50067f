"""Exact comparison with cantools on a 120k-frame log of the project DBC (python-can writer).

Frames carry random-but-valid signal values, 5 % arbitrary raw values (J1939 indicators) and,
for J1939 messages, random source addresses and priorities: every one must decode (PGN
matching) and every value must equal cantools' ``Message.decode(decode_choices=False)``.
"""

from __future__ import annotations

import numpy as np
from logdecode_helpers import to_messages, write_log

from canlog import decode_file, synth
from controller import j1939

N = 120_000


def test_120k_frames_identical_to_cantools(tmp_path, project_db, project_layouts) -> None:
    batch = synth.random_frames(project_layouts, N, seed=11, invalid_fraction=0.05, random_sa=True)
    path = tmp_path / "run.log"
    write_log(path, to_messages(batch))
    tables, summary = decode_file(path, project_db)
    assert summary.frames == N
    assert summary.decoded_frames == N
    assert summary.bad_count == 0 and summary.unknown_frames == 0
    by_name = {m.name: m for m in project_layouts}
    which = {}
    for m in project_layouts:
        key = j1939.pgn_key(m.frame_id)
        which[key] = m.name
    names = [which[j1939.pgn_key(int(cid))] for cid in batch.can_id.tolist()]
    cursor = {name: 0 for name in tables}
    checked = nulls = 0
    for i in range(N):
        name = names[i]
        tab = tables[name]
        row = cursor[name]
        cursor[name] += 1
        msg = project_db.get_message_by_name(name)
        payload = batch.data[i, : batch.length[i]].tobytes()
        ref = msg.decode(payload, decode_choices=False)
        raw = msg.decode(payload, decode_choices=False, scaling=False)
        assert tab.timestamp_s[row] == batch.timestamp_s[i]
        assert tab.source_address[row] == batch.can_id[i] & 0xFF
        for sig in by_name[name].signals:
            values, valid = tab.columns[sig.name]
            if valid is not None and not valid[row]:
                assert sig.status_of(raw[sig.name]) != j1939.Status.VALID
                nulls += 1
                continue
            assert sig.status_of(raw[sig.name]) == j1939.Status.VALID
            got = values[row].item()
            assert got == ref[sig.name] and type(got) is type(ref[sig.name]), (name, sig.name)
            checked += 1
    assert all(cursor[n] == len(tables[n]) for n in tables)
    assert checked > 1_000_000
    # the J1939 rule was exercised, not just valid data (EcoAuth's MAC bytes have no N/A range,
    # so the share of nullable fields depends on the DBC's message mix)
    assert nulls > 5_000
    # the summary's null counts are the same values
    counted = sum(sum(c.values()) for m in summary.messages.values() for c in m.nulls.values())
    assert counted == nulls
    assert (
        np.isnan(tables["EEC1"].as_float("EngSpeed")).sum()
        == (~tables["EEC1"].valid("EngSpeed")).sum()
    )
