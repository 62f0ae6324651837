"""The oracle backbone for the tests (it lives in the library: :mod:`geo6dpose.features.oracle`).

The tests' default view set is coarser than the library's (alpha 45 deg) to keep them fast.
"""
from __future__ import annotations

from geo6dpose.features.oracle import FLAT, OracleBackbone, coordinate_coloured  # noqa: F401
from geo6dpose.features.oracle import oracle_onboarding as _oracle_onboarding


def oracle_onboarding(alpha: float = 45.0, delta: float = 60.0):
    return _oracle_onboarding(alpha, delta)
