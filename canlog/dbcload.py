"""Load the DBCs engineers actually have: what CANdb++ opens, under every cantools version.

Real Vector J1939 databases carry entries cantools refuses or skips:

* ``VAL_`` / ``SIG_VALTYPE_`` entries for signals no message defines (cantools >= 45.1 raises
  ``unused VAL_ entries in DBC`` unconditionally, 45.0 loads the file);
* ``VECTOR__INDEPENDENT_SIG_MSG`` (frame id 0xC0000000, DLC 0), the pseudo-message that holds
  CANdb++'s unassigned signals, with value tables of its own (cantools skips the message but
  not its ``VAL_`` entries);
* other DLC-0 pseudo-messages whose signals cannot fit in their zero bytes.

CANdb++ opens these files, so they load here: the unused entries are removed from the text
before cantools parses it, pseudo-messages are dropped after, and :class:`LoadReport` says what
was ignored and how much (the CLI prints it as one warning line). ``strict=True``
(``--strict-dbc``) refuses such a file instead, with the same account, and loads with cantools'
own strict checks. Everything here is plain text work, so it behaves the same under every
cantools version the package allows.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import pickle
import re
from dataclasses import dataclass, field
from pathlib import Path

from controller import layout

#: Frame id CANdb++ gives the pseudo-message of unassigned signals (extended flag | 0x40000000).
INDEPENDENT_ID = 0xC0000000
INDEPENDENT_NAME = "VECTOR__INDEPENDENT_SIG_MSG"

_BO = re.compile(r"^[ \t]*BO_[ \t]+(\d+)[ \t]+(\w+)[ \t]*:[ \t]*(\d+)", re.M)
_SG = re.compile(r"^[ \t]*SG_[ \t]+(\w+)[ \t]*(?:[mM]\d*[mM]?[ \t]*)?:", re.M)
# VAL_ <id> <signal> {<int> "<text>"} ;  (texts may hold ';' and span lines)
_VAL = re.compile(r'^[ \t]*VAL_[ \t]+(\d+)[ \t]+(\w+)(?:\s+-?\d+\s+"(?:[^"\\]|\\.)*")*\s*;', re.M)
_VALTYPE = re.compile(r"^[ \t]*SIG_VALTYPE_[ \t]+(\d+)[ \t]+(\w+)[ \t]*:?[ \t]*\d+[ \t]*;", re.M)


class DbcLoadError(layout.LayoutError):
    """The DBC cannot be loaded (or, with ``strict``, needed entries ignored); names the file."""


@dataclass
class LoadReport:
    """What loading had to ignore to accept a file CANdb++ accepts."""

    path: str
    unused_val: list[str] = field(default_factory=list)
    """``VAL_ <id> <signal>`` entries for signals no message defines."""
    unused_valtype: list[str] = field(default_factory=list)
    """``SIG_VALTYPE_ <id> <signal>`` entries for signals no message defines."""
    pseudo_messages: list[str] = field(default_factory=list)
    """``NAME (DLC 0, n signals)`` of pseudo-messages dropped (VECTOR__INDEPENDENT_SIG_MSG...)."""

    def __bool__(self) -> bool:
        return bool(self.unused_val or self.unused_valtype or self.pseudo_messages)

    def describe(self) -> str:
        """One line: what was ignored and how much (empty if nothing)."""
        parts = []
        if self.unused_val:
            parts.append(f"{len(self.unused_val)} VAL_ entries of undefined signals")
        if self.unused_valtype:
            parts.append(f"{len(self.unused_valtype)} SIG_VALTYPE_ entries of undefined signals")
        if self.pseudo_messages:
            parts.append(
                f"{len(self.pseudo_messages)} DLC-0 pseudo-message"
                f"{'s' if len(self.pseudo_messages) > 1 else ''} "
                f"({', '.join(self.pseudo_messages[:3])}"
                f"{', ...' if len(self.pseudo_messages) > 3 else ''})"
            )
        return "; ".join(parts)

    def as_dict(self) -> dict:
        return {
            "unused_val": self.unused_val,
            "unused_sig_valtype": self.unused_valtype,
            "pseudo_messages": self.pseudo_messages,
        }


def _defined_signals(text: str) -> tuple[set[tuple[int, str]], dict[int, tuple[str, int, int]]]:
    """({(dbc frame id, signal)} of real messages, {dbc id: (name, dlc, signals)} of all)."""
    defined: set[tuple[int, str]] = set()
    messages: dict[int, tuple[str, int, int]] = {}
    bos = list(_BO.finditer(text))
    for k, bo in enumerate(bos):
        end = bos[k + 1].start() if k + 1 < len(bos) else len(text)
        # signals are the SG_ lines right after the BO_ line, up to the first other statement
        body = text[bo.end() : end]
        stop = re.search(r"^[ \t]*(?!SG_)\S", body[body.find("\n") + 1 :], re.M)
        if stop is not None:
            body = body[: body.find("\n") + 1 + stop.start()]
        fid, name, dlc = int(bo.group(1)), bo.group(2), int(bo.group(3))
        sigs = [m.group(1) for m in _SG.finditer(body)]
        messages[fid] = (name, dlc, len(sigs))
        if not _is_pseudo(fid, name, dlc, len(sigs)):
            defined.update((fid, s) for s in sigs)
    return defined, messages


def _is_pseudo(fid: int, name: str, dlc: int, nsignals: int) -> bool:
    """A message that cannot be on a bus: CANdb++'s unassigned-signal holder, or DLC 0 with
    signals that cannot fit."""
    return name == INDEPENDENT_NAME or fid == INDEPENDENT_ID or (dlc == 0 and nsignals > 0)


def clean_text(text: str, path: str = "<dbc>") -> tuple[str, LoadReport]:
    """The DBC text without entries for undefined signals, and what was removed."""
    report = LoadReport(path)
    defined, messages = _defined_signals(text)
    for fid, (name, dlc, nsig) in messages.items():
        if _is_pseudo(fid, name, dlc, nsig):
            report.pseudo_messages.append(f"{name} (DLC {dlc}, {nsig} signals)")

    def strip(pattern: re.Pattern, bucket: list[str], label: str):
        def repl(m: re.Match) -> str:
            key = (int(m.group(1)), m.group(2))
            if key in defined:
                return m.group(0)
            bucket.append(f"{label} {key[0]} {key[1]}")
            return ""

        return pattern.sub(repl, text)

    text = strip(_VAL, report.unused_val, "VAL_")
    text = strip(_VALTYPE, report.unused_valtype, "SIG_VALTYPE_")
    return text, report


def load(path: str | Path | None = None, strict: bool = False):
    """``(cantools Database, LoadReport)`` for a DBC (other formats: cantools as is).

    ``strict``: refuse a file that needed anything ignored (the error lists it), and use
    cantools' strict checks (overlapping signals, signals outside their frame).
    """
    path = Path(path) if path is not None else layout.default_dbc_path()
    if path.suffix.lower() != ".dbc":
        return layout.load_database(path, strict=strict), LoadReport(str(path))
    import cantools

    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such DBC file") from None
    except OSError as exc:
        raise DbcLoadError(f"{path}: cannot read DBC: {exc.strerror or exc}") from None
    text = raw.decode("cp1252", "replace")  # cantools' default encoding for DBC files
    cleaned, report = clean_text(text, str(path))
    if strict and report:
        raise DbcLoadError(
            f"{path}: refused with --strict-dbc: {report.describe()} (CANdb++ accepts these; "
            "drop --strict-dbc to load the file ignoring them)"
        )
    try:
        db = cantools.database.load_string(cleaned, database_format="dbc", strict=strict)
    except Exception as exc:  # cantools raises several types; name the file in every case
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise DbcLoadError(f"{path}: cannot load DBC: {first}") from exc
    pseudo = [
        m
        for m in db.messages
        if _is_pseudo(
            m.frame_id | (0x80000000 if m.is_extended_frame else 0),
            m.name,
            m.length,
            len(m.signals),
        )
    ]
    if pseudo:
        for m in pseudo:
            db.messages.remove(m)
        db.refresh()
    return db, report


# --- compiled DBCs, cached between runs -----------------------------------------------------


@dataclass(frozen=True)
class MessageStub:
    """A DBC message the decoder cannot decode (multiplexed...): only matched and counted."""

    name: str
    frame_id: int
    is_extended: bool
    j1939: bool


@dataclass
class CompiledDbc:
    """What decoding needs from a DBC, with no cantools object in it (so it can be cached)."""

    name: str
    layouts: list
    """``controller.layout.MessageLayout`` of every decodable message, in DBC order."""
    skipped: dict[str, str]
    """Message name -> why it cannot be decoded."""
    stubs: list[MessageStub]
    report: LoadReport


def compile_db(db, name: str = "<database>", report: LoadReport | None = None) -> CompiledDbc:
    """Compile a loaded cantools Database."""
    layouts, skipped = layout.compile_database(db, skip_unsupported=True)
    stubs = [
        MessageStub(
            m.name, m.frame_id, m.is_extended_frame, m.protocol == "j1939" and m.is_extended_frame
        )
        for m in db.messages
        if m.name in skipped
    ]
    return CompiledDbc(name, layouts, skipped, stubs, report or LoadReport(name))


#: Bump when CompiledDbc's meaning changes without a change to the files in _CODE.
_CACHE_FORMAT = 1
_CODE = ("controller/layout.py", "controller/j1939.py", "canlog/dbcload.py")


def cache_dir() -> Path:
    """``$ECOSHIFT_CACHE_DIR``, else ``$XDG_CACHE_HOME/ecoshift``, else ``~/.cache/ecoshift``."""
    env = os.environ.get("ECOSHIFT_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "ecoshift"


def _fingerprint(raw: bytes, strict: bool) -> str:
    """Cache key: the DBC's bytes, strictness, this code and the installed cantools."""
    h = hashlib.sha256(raw)
    h.update(f"|{strict}|{_CACHE_FORMAT}|".encode())
    root = Path(__file__).resolve().parents[1]
    for rel in _CODE:
        h.update((root / rel).read_bytes())
    spec = importlib.util.find_spec("cantools")
    if spec is not None and spec.origin:
        st = os.stat(spec.origin)
        h.update(f"|{spec.origin}|{st.st_mtime_ns}|{st.st_size}".encode())
    return h.hexdigest()[:32]


def compile_file(
    path: str | Path | None = None, strict: bool = False, cache: bool = True
) -> CompiledDbc:
    """Load (``load``) and compile a DBC, through a cache keyed by its content.

    Parsing a DBC needs cantools (importing it alone takes ~0.15 s of CPU, parsing a big
    Vector J1939 database seconds); a decode run needs only the compiled layouts. They are
    pickled in :func:`cache_dir` keyed by the file's bytes, ``strict``, the compiling code and
    the cantools installation, so a changed DBC, code or cantools is compiled afresh. A cache
    that cannot be read or written is ignored (the file is then parsed every time).
    """
    path = Path(path) if path is not None else layout.default_dbc_path()
    if not cache or path.suffix.lower() != ".dbc":
        db, report = load(path, strict)
        return compile_db(db, str(path), report)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such DBC file") from None
    except OSError as exc:
        raise DbcLoadError(f"{path}: cannot read DBC: {exc.strerror or exc}") from None
    key = _fingerprint(raw, strict)
    cached = cache_dir() / f"dbc-{key}.pkl"
    try:
        with open(cached, "rb") as fh:
            got = pickle.load(fh)
        if isinstance(got, CompiledDbc):
            got.name = str(path)
            got.report.path = str(path)
            return got
    except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ImportError):
        pass
    db, report = load(path, strict)
    compiled = compile_db(db, str(path), report)
    try:
        cached.parent.mkdir(parents=True, exist_ok=True)
        tmp = cached.with_suffix(f".{os.getpid()}.tmp")
        with open(tmp, "wb") as fh:
            pickle.dump(compiled, fh, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(tmp, cached)
    except OSError:
        pass
    return compiled
