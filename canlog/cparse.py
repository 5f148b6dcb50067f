"""The C candump line parser (``candump_parse.c``): built with ``cc`` on first use, via ctypes.

Parsing candump text with numpy column operations costs ~0.15 CPU-s per million lines; the C
loop does the plain lines (``(sec.frac) iface ID#hexdata``) in one pass over the bytes. It
accepts a line only when it is sure of it; every other line is left to the numpy/Python path
of :mod:`canlog.candump`, so results and bad-record reports do not depend on the C path.

The library is compiled once per source and flags into :func:`canlog.dbcload.cache_dir`
(written to a temporary file and renamed, so racing processes are safe) and loaded from there
afterwards. Without a compiler, when the build fails, or with ``ECOSHIFT_NO_C_PARSE=1`` the
numpy path is used (one debug-level log line). ctypes drops the GIL during the call, so the
decode worker threads parse in parallel.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import subprocess
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from controller.c_compiler import find_compiler

_SOURCE = Path(__file__).with_name("candump_parse.c")
#: No -ffast-math (timestamps must be the correctly rounded quotient), no -march=native (a
#: cache directory may be shared by machines).
CFLAGS = ("-O2", "-std=c99", "-fPIC", "-shared")
MAXCH = 64
MAXNAME = 32
_ABI = 1
_log = logging.getLogger(__name__)
_lock = threading.Lock()
_state: dict[str, object] = {}

_P = ctypes.c_void_p
_I64 = ctypes.c_int64


def disabled() -> bool:
    """``ECOSHIFT_NO_C_PARSE=1``: use the numpy path (read on every call, for tests)."""
    return os.environ.get("ECOSHIFT_NO_C_PARSE", "") not in ("", "0")


def _build() -> Path:
    """The cached library's path, compiling it first if needed (raises on any failure)."""
    from canlog.dbcload import cache_dir

    cc = find_compiler()  # CompilerMissing: the numpy path (see library())
    src = _SOURCE.read_bytes()
    key = hashlib.sha256(src + b"\0" + cc.encode() + b"\0" + " ".join(CFLAGS).encode())
    out_dir = cache_dir()
    lib = out_dir / f"candump-parse-{key.hexdigest()[:24]}.so"
    if lib.is_file():
        return lib
    out_dir.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="candump-parse.", suffix=".so.tmp", dir=out_dir)
    os.close(fd)
    try:
        cmd = [cc, *CFLAGS, "-o", tmp, str(_SOURCE)]
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        if res.returncode != 0:
            raise RuntimeError(f"`{' '.join(cmd)}` failed: {res.stderr.strip()[:500]}")
        os.chmod(tmp, 0o755)  # mkstemp's 0600 would hide it from others sharing the cache
        os.replace(tmp, lib)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return lib


def _load():
    lib = ctypes.CDLL(str(_build()))
    lib.ecoshift_cparse_abi.restype = ctypes.c_int
    lib.ecoshift_cparse_abi.argtypes = []
    if lib.ecoshift_cparse_abi() != _ABI:
        raise RuntimeError("candump parser library has another ABI version")
    lib.ecoshift_count_lines.restype = _I64
    lib.ecoshift_count_lines.argtypes = [_P, _I64]
    lib.ecoshift_candump_parse.restype = _I64
    lib.ecoshift_candump_parse.argtypes = [_P, _I64, _I64, *[_P] * 13]
    return lib


def library():
    """The loaded library, or None (disabled, no compiler, build or load failed)."""
    if disabled():
        return None
    if "lib" not in _state:
        with _lock:  # the decode workers reach this together: build once
            if "lib" not in _state:
                try:
                    _state["lib"] = _load()
                except Exception as exc:  # any failure: the numpy path, never an error
                    _log.debug("C candump parser not used (numpy path instead): %s", exc)
                    _state["lib"] = None
    return _state["lib"]


@dataclass
class Parsed:
    """One entry per line (split as :func:`canlog.textscan.split_lines`); ``code`` 0: not
    parsed (columns zero), 1: parsed, 2: parsed but the numpy path would take it per line."""

    ts: np.ndarray
    ids: np.ndarray
    ext: np.ndarray
    dlen: np.ndarray
    kind: np.ndarray
    chan: np.ndarray
    data: np.ndarray
    code: np.ndarray
    names: list[str]
    first_fast: np.ndarray
    first_slow: np.ndarray
    rejected: int

    @property
    def nlines(self) -> int:
        return int(self.code.shape[0])


def parse(text: np.ndarray) -> Parsed | None:
    """Parse a uint8 array of candump text with the C kernel; None when it is not available."""
    lib = library()
    if lib is None:
        return None
    text = np.ascontiguousarray(text)
    addr = text.ctypes.data
    nbytes = int(text.shape[0])
    n = int(lib.ecoshift_count_lines(addr, nbytes))
    cols = (
        np.empty(n, np.float64),
        np.empty(n, np.uint32),
        np.empty(n, bool),
        np.empty(n, np.uint8),
        np.empty(n, np.uint8),
        np.empty(n, np.uint16),
        np.empty((n, 8), np.uint8),
        np.empty(n, np.uint8),
    )
    names = np.zeros(MAXCH * MAXNAME, np.uint8)
    name_len = np.zeros(MAXCH, np.int32)
    first_fast = np.zeros(MAXCH, np.int64)
    first_slow = np.zeros(MAXCH, np.int64)
    nch = np.zeros(1, np.int32)
    args = [c.ctypes.data for c in (*cols, names, name_len, first_fast, first_slow, nch)]
    rejected = int(lib.ecoshift_candump_parse(addr, nbytes, n, *args))
    if rejected < 0:
        return None
    k = int(nch[0])
    raw = names.tobytes()
    labels = [raw[i * MAXNAME : i * MAXNAME + name_len[i]].decode("ascii") for i in range(k)]
    return Parsed(*cols, labels, first_fast[:k], first_slow[:k], rejected)


def whole_batch(p: Parsed, source_bytes: int):
    """The chunk's FrameBatch when every line was parsed (``p.rejected == 0``).

    Channels are numbered as the numpy path numbers them: that path meets a name first in
    the line group (ordered by length * 128 + offset of ``#``) that it parses column-wise,
    and only then on the lines it parses one by one (code 2), in line order.
    """
    from canlog.frames import FrameBatch

    k = len(p.names)
    none = np.iinfo(np.int64).max
    ff, fs = p.first_fast.tolist(), p.first_slow.tolist()
    order = sorted(range(k), key=lambda c: (0, ff[c]) if ff[c] != none else (1, fs[c]))
    chan = p.chan
    if order != list(range(k)):
        lut = np.empty(k, np.uint16)
        lut[order] = np.arange(k, dtype=np.uint16)
        chan = lut[chan]
    return FrameBatch(
        timestamp_s=p.ts,
        can_id=p.ids,
        is_extended=p.ext,
        length=p.dlen,
        data=p.data,
        kind=p.kind,
        channel=chan,
        channels=[p.names[c] for c in order],
        records=p.nlines,
        source_bytes=source_bytes,
    )


def adopt_group(p: Parsed, rows: np.ndarray, channels: list[str]) -> np.ndarray | None:
    """For the numpy general path: a line group the C kernel parsed whole.

    Returns the rows the numpy block parser would have parsed (code 1; the others go to its
    per-line parser, as they would without C), after numbering their channels into
    ``channels`` the way the block parser does (first appearance in the group); None if some
    line of the group was not parsed by C (the numpy path then parses the group itself).
    """
    pc = p.code[rows]
    if not pc.all():
        return None
    fr = rows[pc == 1]
    cc = p.chan[fr]
    u, first = np.unique(cc, return_index=True)
    names = {name: i for i, name in enumerate(channels)}
    lut = np.zeros(len(p.names), np.uint16)
    for c in u[np.argsort(first)].tolist():
        lut[c] = names.setdefault(p.names[c], len(names))
    channels[:] = [""] * len(names)
    for name, code in names.items():
        channels[code] = name
    p.chan[fr] = lut[cc]
    return fr
