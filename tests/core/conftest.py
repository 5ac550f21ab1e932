"""Fixtures shared by tests/core."""
from __future__ import annotations

import pytest

from core import solver


@pytest.fixture
def refiners(monkeypatch):
    """The :class:`core.refinement.Refiner` objects that ``solver.solve`` makes while the test
    runs, in order (a list, filled as solves happen): what refinement kept aside and how."""
    made = []

    class Keep(solver.Refiner):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            made.append(self)

    monkeypatch.setattr(solver, "Refiner", Keep)
    return made
