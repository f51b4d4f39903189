import numpy as np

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
