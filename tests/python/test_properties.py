# SPDX-License-Identifier: Apache-2.0
"""Property tests over every public binding (hypothesis, derandomized): for finite input of any
magnitude each call raises ValueError or returns a result without NaN (infinities only where the
target allows them). The targets live in fuzz_targets.py, shared with scripts/fuzz_bindings.py,
which counts the outcomes instead of asserting."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import fuzz_targets

_REAL = st.one_of(
    st.floats(allow_nan=False, allow_infinity=False),
    st.floats(min_value=-50, max_value=50),
    st.sampled_from([0.0, -0.0, 5e-324, 1e-310, 1e154, 1e308, -1e308]),
)
_PROB = st.one_of(
    st.floats(min_value=0.0, max_value=1.0),
    st.sampled_from([0.0, 1.0, 1 - 1e-16, 1e-310, -0.5, 1.5, 5e-324]),
)
_INT = st.one_of(st.integers(-5, 100), st.sampled_from([2**31, 2**32 + 7, 2**63, 2**64, -(2**63)]))


class HypothesisDraw:
    """fuzz_targets.Draw over hypothesis' data object."""

    def __init__(self, data: st.DataObject) -> None:
        self.data = data

    def real(self) -> float:
        return self.data.draw(_REAL)

    def small(self) -> float:
        return self.data.draw(st.floats(min_value=-50, max_value=50))

    def positive(self) -> float:
        return self.data.draw(st.floats(min_value=1e-3, max_value=50))

    def integer(self) -> int:
        return self.data.draw(_INT)

    def choice(self, n: int) -> int:
        return self.data.draw(st.integers(0, n - 1))

    def prob(self) -> float:
        return self.data.draw(_PROB)


_TARGETS = fuzz_targets.targets()


@pytest.mark.parametrize("name,call,allow_inf", _TARGETS, ids=[t[0] for t in _TARGETS])
@settings(
    max_examples=60,
    derandomize=True,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)
@given(data=st.data(), hostile=st.booleans())
def test_binding_gives_value_error_or_finite_result(name, call, allow_inf, data, hostile):
    got = fuzz_targets.outcome(call, HypothesisDraw(data), hostile, allow_inf)
    assert got in ("ok", "ValueError"), f"{name}: {got}"
