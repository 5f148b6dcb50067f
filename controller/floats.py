"""numpy's ``maximum`` / ``minimum`` for two Python floats.

The controller's hot path runs one vehicle per cycle in plain floats (a numpy ufunc on a scalar
costs about a microsecond) but must stay bit-identical to the batch functions it stands in for.
Python's ``max``/``min`` differ from numpy in two corners: numpy returns the *second* operand on
a tie (so ``np.maximum(-0.0, 0.0)`` is ``0.0``) and NaN if *either* operand is NaN.
"""

from __future__ import annotations


def np_maximum(a: float, b: float) -> float:
    """``float(np.maximum(a, b))`` without numpy."""
    return a if a > b or a != a else b


def np_minimum(a: float, b: float) -> float:
    """``float(np.minimum(a, b))`` without numpy."""
    return a if a < b or a != a else b
