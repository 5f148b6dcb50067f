"""Fast, J1939-aware decoding of captured CAN logs (``ecoshift decode`` / ``ecoshift plot``).

Logs (candump ``.log``, ``.asc``, ``.blf``, ``.trc``, ``.csv``, and ``.gz`` of each) are read in
chunks as numpy arrays, matched to DBC messages (by PGN for J1939 DBCs, so other source
addresses decode), and decoded with numpy from the same compiled layouts as the codec
(``controller.layout``): values are identical to cantools', J1939 not-available / error values
are null, and everything that could not be decoded is counted in the summary.

Public API (torch-free; pyarrow and matplotlib are imported only when writing files / plots)::

    from canlog import decode_logs, decode_file, DecodeOptions
    tables, summary = decode_file("run.log", "dbc/ecoshift.dbc")
    tables["EEC1"].as_float("EngSpeed")        # NaN where the engine said "not available"
    print(summary.render())

See docs/decode.md.
"""

from canlog.decoded import MessageTable
from canlog.pipeline import (
    DecodeOptions,
    Decoder,
    MemorySink,
    decode_file,
    decode_logs,
)
from canlog.summary import DecodeSummary

__all__ = [
    "DecodeOptions",
    "DecodeSummary",
    "Decoder",
    "MemorySink",
    "MessageTable",
    "decode_file",
    "decode_logs",
]
