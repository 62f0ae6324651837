"""views.num_directions / num_inplane at the edges of their checks: the overflow of 4 pi / alpha^2
(subnormal alpha^2) on both sides, and which of the two ConfigErrors an out-of-range step gets
(the range message names the valid interval; "divide" / "too small" are for in-range values)."""
from __future__ import annotations

import math

import pytest

from geo6dpose.errors import ConfigError
from geo6dpose.onboarding import views as V

BIG = 1.7976931348623157e308  # float64 max


def _alpha_for_cap(cap):
    """An alpha (deg) whose math.radians(alpha) ** 2 is cap (to a few ulps)."""
    return math.degrees(math.sqrt(cap))


def test_count_that_overflows_float64_is_refused():
    """alpha^2 = 2e-308 (alpha ~ 8e-153 deg): 4 pi / alpha^2 = 6e308 overflows to inf (while
    4 / pi / alpha^2 would not), so the count is refused as too small, not an OverflowError."""
    alpha = _alpha_for_cap(2e-308)
    cap = math.radians(alpha) ** 2
    assert 0 < cap and math.isinf(4 * math.pi / cap) and math.isfinite(4 / math.pi / cap)
    with pytest.raises(ConfigError, match="too small"):
        V.num_directions(alpha)
    with pytest.raises(ConfigError, match="too small"):
        V.num_views(alpha, 60)


def test_largest_finite_count_is_returned():
    """alpha^2 = 8e-308: 4 pi / alpha^2 = 1.57e308 is finite (5 pi / alpha^2 would not be): the
    count is floor of it, a finite (if absurd) integer."""
    alpha = _alpha_for_cap(8e-308)
    cap = math.radians(alpha) ** 2
    assert 4 * math.pi / cap < BIG and math.isinf(5 * math.pi / cap)
    assert V.num_directions(alpha) == math.floor(4 * math.pi / cap) > 10**307


@pytest.mark.parametrize("alpha", [0, 0.0, -1e-300, 180.0000001, 181])
def test_out_of_range_spacing_names_the_range(alpha):
    with pytest.raises(ConfigError, match=r"alpha_deg must be a number of degrees in \(0, 180\], got"):
        V.num_directions(alpha)


@pytest.mark.parametrize("delta", [0, -60, 360.5, 361, 361.0])
def test_out_of_range_step_names_the_range(delta):
    """360.5 and 361 fail the range test, not (only) the divisibility one: the message says why."""
    with pytest.raises(ConfigError, match=r"delta_deg must be a number of degrees in \(0, 360\], got"):
        V.num_inplane(delta)


@pytest.mark.parametrize("delta", [7, 200, 359.9])
def test_in_range_step_that_does_not_divide_360(delta):
    with pytest.raises(ConfigError, match="delta_deg must divide 360, got"):
        V.num_inplane(delta)
