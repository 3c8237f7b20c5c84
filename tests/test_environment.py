"""The simulated plate's tables: looked up by scalar code that gives numpy's numbers."""

from __future__ import annotations

import numpy as np
from hypothesis import example, given
from hypothesis import strategies as st

from stagectl.sim.environment import interp

finite = st.floats(-1e3, 1e3, allow_nan=False)


tables = st.lists(st.tuples(finite, finite), min_size=1, max_size=8, unique_by=lambda p: p[0])


@given(tables, finite)
@example(points=[(-93.5, 0.0), (0.0, 1.0), (1.0, 0.0)], x=0.0)  # at a table point: its value
@example(points=[(0.0, -1000.0), (1e-310, 1000.0)], x=5e-311)  # a slope that overflows
def test_interp_is_numpys_for_one_point(points: list[tuple[float, float]], x: float) -> None:
    xp, fp = (np.array(v) for v in zip(*sorted(points), strict=True))
    # Two points a subnormal apart give a slope that overflows: numpy's own interp does so
    # silently in C; the same sums on numpy scalars here (interp is not compiled in a
    # test) warn. The numbers are still compared, whatever they are.
    with np.errstate(over="ignore"):
        assert interp(x, xp, fp) == np.interp(x, xp, fp)
