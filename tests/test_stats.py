import hashlib
import math

import numpy as np

from swarm.stats import halved_tick, nan_stats, split_tick, steady_window_start, steps_to_stable, trace_sha256


def test_trace_hash_is_sha256_of_little_endian_float64() -> None:
    t = np.array([1.5, 2.25, -3.0])
    assert trace_sha256(t) == hashlib.sha256(t.astype("<f8").tobytes()).hexdigest()
    assert trace_sha256(t.astype(">f8")) == trace_sha256(t)


def test_steps_to_stable_finds_when_the_moving_average_settles() -> None:
    trace = np.concatenate([np.linspace(1000, 100, 3000), np.full(5000, 100.0)])
    t = steps_to_stable(trace, steady=100.0, window=500)
    # the 500-step average is within 10% of 100 once it covers values under about 110
    assert 2900 < t < 3500


def test_steps_to_stable_is_none_when_the_trace_never_settles() -> None:
    trace = np.linspace(1000, 0, 8000)
    assert steps_to_stable(trace, steady=float(trace[-1600:].mean())) is None


def test_the_steady_window_is_the_last_fifth() -> None:
    assert steady_window_start(8000) == 6400


def test_split_tick_is_where_both_tools_hold_three_robots_for_good() -> None:
    rows = [(100, 10, 10), (200, 19, 1), (300, 2, 18), (400, 4, 16), (500, 3, 17), (600, 9, 11)]
    assert split_tick(rows) == 400  # divided at 100, lost at 200 and 300, divided from 400 on
    assert split_tick(rows, least=4) == 600
    assert split_tick(rows + [(700, 20, 0)]) is None  # not divided at the end
    assert split_tick([]) is None and split_tick([(100, 3, 3)]) == 100


def test_halved_tick_is_the_first_interval_with_both_zones_under_half_their_first_dirt() -> None:
    rows = [(100, 80.0, 60.0), (200, 30.0, 50.0), (300, 45.0, 29.0), (400, 39.9, 29.9), (500, 10.0, 10.0)]
    assert halved_tick(rows) == 400  # at 300 the sweep zone is back above 40
    assert halved_tick(rows[:4]) == 400 and halved_tick(rows[:3]) is None and halved_tick([]) is None


def test_the_steady_window_holds_at_least_one_step() -> None:
    assert steady_window_start(3) == 2 and steady_window_start(1) == 0  # a fifth of 3 is 0: one step
    assert steady_window_start(10) == 8


def test_steps_to_stable_is_the_tick_ending_the_first_window_that_stays_within_tolerance() -> None:
    """600 ones then 100s, window 100: the window from index k holds 600 - k ones and averages 100 - 0.99 (600 - k),
    outside 10% of 100 up to k = 589 (11 ones), inside from k = 590 on: that window ends at index 689, tick 690."""
    trace = np.concatenate([np.ones(600), np.full(1400, 100.0)])
    assert steps_to_stable(trace, steady=100.0, window=100) == 690
    assert steps_to_stable(np.full(2000, 100.0), steady=100.0, window=100) == 100  # settled from the first window


def test_steps_to_stable_clamps_its_window_to_half_a_short_trace() -> None:
    """300 ticks, the default window of 500: the window is 150; 50 ones then 100s is inside from k = 35 (15 ones)."""
    trace = np.concatenate([np.ones(50), np.full(250, 100.0)])
    assert steps_to_stable(trace, steady=100.0) == 35 + 150


def test_nan_stats_leaves_out_nan() -> None:
    assert nan_stats(np.array([np.nan, 1.0, 3.0])) == (1.0, 2.0, 3.0)
    assert all(math.isnan(x) for x in nan_stats(np.array([np.nan, np.nan])))
