import math

import numpy as np
import pytest

from worldsim.dirt import DirtField, dirt_curve, interval_for_dirt, periodic_mean_dirt


def test_curve_starts_at_zero_is_convex_first_and_saturates() -> None:
    ages = np.arange(0, 4000)
    d = dirt_curve(ages, 100.0, 398.0)
    assert d[0] == 0.0
    assert np.all(np.diff(d) >= 0)
    second = np.diff(d, 2)
    assert second[:100].min() > 0  # convex at first: dirt grows faster and faster
    assert second[-100:].max() <= 0  # then it saturates
    assert abs(d[-1] - 100.0) < 1e-9


def test_paper_scale_cleaned_every_363_steps_averages_about_22() -> None:
    assert 21.0 < periodic_mean_dirt(363, 100.0, 398.0) < 23.0
    assert abs(interval_for_dirt(periodic_mean_dirt(363, 100.0, 398.0), 100.0, 398.0) - 363) < 1.5


def test_cleaning_resets_a_cell_and_it_grows_again(rng: np.random.Generator) -> None:
    field = DirtField(10, 100.0, 398.0, 3000, rng)
    before = field.levels(100)
    assert before[3] > 0
    field.clean(np.array([3]), 100)
    assert field.levels(100)[3] == 0.0
    assert field.levels(200)[3] == dirt_curve(100, 100.0, 398.0)
    others = np.delete(np.arange(10), 3)
    assert np.all(field.levels(200)[others] >= before[others])


def test_initial_ages_are_spread_up_to_the_maximum(rng: np.random.Generator) -> None:
    field = DirtField(5000, 100.0, 398.0, 3000, rng)
    assert field.last_clean.max() <= 0 and field.last_clean.min() >= -3000
    assert np.std(field.last_clean) > 500


@pytest.mark.parametrize("tau_c", [398.0, 50.0, 7.3, 1.0])
def test_the_lookup_table_reaches_d_max_at_its_cap_and_a_cell_older_than_the_cap_holds_d_max(
        tau_c: float, rng: np.random.Generator) -> None:
    field = DirtField(50, 100.0, tau_c, 10, rng)
    assert field.table.size == field.cap + 1 and field.table[field.cap] == 100.0
    assert field.table[field.cap] == dirt_curve(field.cap, 100.0, tau_c)
    assert np.all(field.levels(10 * field.cap + 20) == 100.0)


def test_a_periodic_mean_averages_the_ages_from_0_to_the_interval_less_one() -> None:
    """Cleaned every 2 steps, a cell holds d(0) then d(1); cleaned every step, always d(0) = 0."""
    d = dirt_curve(np.arange(3.0), 100.0, 398.0)
    assert periodic_mean_dirt(2, 100.0, 398.0) == (d[0] + d[1]) / 2
    assert periodic_mean_dirt(1, 100.0, 398.0) == 0.0
    assert periodic_mean_dirt(3, 100.0, 398.0) == pytest.approx((d[0] + d[1] + d[2]) / 3, rel=1e-15)


def test_dirt_no_cleaning_period_reaches_gives_an_infinite_interval() -> None:
    top = periodic_mean_dirt(20 * 398.0, 100.0, 398.0)  # the longest period the bisection considers
    assert interval_for_dirt(100.0, 100.0, 398.0) == math.inf
    assert interval_for_dirt(top, 100.0, 398.0) == math.inf
    assert math.isfinite(interval_for_dirt(0.99 * top, 100.0, 398.0))
