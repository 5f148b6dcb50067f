"""Line splitting for the vectorised text-log parsers (candump, ASC)."""

from __future__ import annotations

import numpy as np


def split_lines(text: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(starts, ends) of every line of a uint8 text array; ``ends`` excludes ``\\n`` and ``\\r``.

    A last line without a newline counts as a line.
    """
    nl = np.flatnonzero(text == 10)
    n = text.shape[0]
    if n and (nl.shape[0] == 0 or nl[-1] != n - 1):
        nl = np.append(nl, n)
    starts = np.empty_like(nl)
    if nl.shape[0]:
        starts[0] = 0
        starts[1:] = nl[:-1] + 1
    ends = nl.copy()
    if ends.shape[0]:
        has = ends > starts
        prev = np.where(has, ends - 1, 0)
        ends -= has & (text[prev] == 13)
    return starts, ends
