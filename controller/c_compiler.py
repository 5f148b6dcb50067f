"""Find the machine's C compiler (stdlib only, so light callers such as the log decoder's C
candump parser need not import the policy runtime to use it)."""

from __future__ import annotations

import os
import shutil


class CompilerMissing(RuntimeError):
    """No C compiler on this machine (``$CC``, cc, gcc, clang)."""


def find_compiler() -> str:
    """``$CC`` if set, else the first of cc, gcc, clang on PATH."""
    cand = [os.environ["CC"]] if os.environ.get("CC") else ["cc", "gcc", "clang"]
    for c in cand:
        path = shutil.which(c)
        if path:
            return path
    raise CompilerMissing(f"no C compiler found (tried {', '.join(cand)}; set $CC)")
