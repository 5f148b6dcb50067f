"""Two separate processes exchange 10,000 29-bit frames over an `ecoshift hub` process."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

N_FRAMES = 10_000

RECEIVER = textwrap.dedent(
    """
    import json, sys
    from controller.bus import open_bus
    url, n = sys.argv[1], int(sys.argv[2])
    with open_bus("remote", url) as bus:
        seqs, ext, ids = [], True, set()
        first = None
        while first is None:  # announce until the sender (which may connect later) answers
            bus.send_frame(0x18FF0001, b"READY")
            first = bus.recv(0.1)
        m = first
        ext &= m.is_extended_id
        ids.add(m.arbitration_id)
        seqs.append(int.from_bytes(m.data[:4], "little"))
        while len(seqs) < n:
            m = bus.recv(10.0)
            if m is None:
                break
            ext &= m.is_extended_id
            ids.add(m.arbitration_id)
            seqs.append(int.from_bytes(m.data[:4], "little"))
    print(json.dumps({"n": len(seqs), "in_order": seqs == sorted(seqs), "unique": len(set(seqs)),
                      "extended": ext, "ids": len(ids), "max_id": max(ids)}))
    """
)
SENDER = textwrap.dedent(
    """
    import sys
    from controller.bus import open_bus
    url, n = sys.argv[1], int(sys.argv[2])
    with open_bus("remote", url) as bus:
        m = bus.recv(20.0)
        assert m is not None and bytes(m.data) == b"READY", m
        for i in range(n):
            can_id = (6 << 26) | (0xFF00 + i % 200) << 8 | 0x27  # 29-bit proprietary B ids
            bus.send_frame(can_id, i.to_bytes(4, "little") + b"\\xff" * 4)
    """
)


def test_two_processes_exchange_10000_frames_in_order(hub_url):
    rx = subprocess.Popen(
        [sys.executable, "-c", RECEIVER, hub_url, str(N_FRAMES)], stdout=subprocess.PIPE, text=True
    )
    tx = subprocess.run([sys.executable, "-c", SENDER, hub_url, str(N_FRAMES)], timeout=120)
    out, _ = rx.communicate(timeout=120)
    assert tx.returncode == 0
    result = json.loads(out)
    assert result == {
        "n": N_FRAMES,
        "in_order": True,
        "unique": N_FRAMES,
        "extended": True,
        "ids": 200,
        "max_id": (6 << 26) | (0xFF00 + 199) << 8 | 0x27,
    }
    assert result["max_id"] > 0x7FF  # really 29-bit
