"""The foundation demo: hub + sender process + decoding receiver, as a user runs it."""

from __future__ import annotations

import subprocess
import sys


def test_demo_exchanges_and_decodes_frames():
    r = subprocess.run(
        [sys.executable, "-m", "ecoshift.cli", "bus-demo"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    out = r.stdout
    assert "EngSpeed=1350.5" in out
    assert "EngSpeed=n/a [NOT_AVAILABLE]" in out  # not 8191.875 rpm
    assert "EngReferenceTorque=1200" in out  # EC1 reassembled from BAM
    assert "refused: bad_length" in out and "refused: bad_checksum" in out
    assert "demo OK" in out
