import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import seed_stats as S  # noqa: E402


def test_iqm_exact_answers():
    assert S.iqm([1.0, 2.0, 3.0]) == 2.0  # fewer than 4: nothing cut
    assert S.iqm([-100.0, 1.0, 2.0, 3.0, 4.0, 100.0, 2.5, 3.5]) == 2.75  # 2 cut from each end
    assert S.iqm([5.0] * 7) == 5.0


def test_bootstrap_interval_is_deterministic_and_brackets_the_statistic():
    values = np.random.default_rng(0).normal(10.0, 2.0, size=9)
    lo, hi = S.bootstrap_ci(values, np.median, seed=3)
    assert (lo, hi) == S.bootstrap_ci(values, np.median, seed=3)
    assert lo <= np.median(values) <= hi and hi - lo < 6.0
    assert S.bootstrap_ci([4.0, 4.0, 4.0]) == (4.0, 4.0)


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="finite"):
        S.summarize([1.0, float("nan")])
    with pytest.raises(ValueError, match="at least one"):
        S.iqm([])
    with pytest.raises(ValueError, match="level"):
        S.bootstrap_ci([1.0, 2.0], level=1.5)


def test_learning_curve_helpers():
    curve = [27.7, 148.0, 200.0, 200.0, 122.0, 200.0]
    assert S.first_reaching(curve, 200.0) == 2 and S.min_after_first(curve, 200.0) == 122.0
    assert S.first_reaching([1.0, 2.0], 200.0) is None and S.min_after_first([1.0, 2.0], 200.0) is None
    summary = S.summarize([200.0, 200.0, 122.0, 200.0, 198.0])
    assert summary["median"] == 200.0 and summary["n"] == 5 and summary["iqr"] == 2.0


def test_docstring_examples():
    import doctest

    assert doctest.testmod(S).failed == 0


def test_cartpole_falls_are_told_apart_by_where_the_cart_ended():
    """recipe_cartpole.classify_falls: after a seed's first 200, a short episode whose cart ended
    within 0.5 m of the track's end (|x| >= 1.9) is an edge fall, any other a pole fall."""
    import doctest

    import recipe_cartpole as RC

    rows = [{"trial": 0, "train/env_steps": 3}]
    rows += [{"trial": t, "train/return": float(n), "train/episode_length": float(n)} for t, n in
             [(1, 2), (2, 200), (3, 4), (4, 200), (5, 3)]]
    x = [0.0] * 3 + [0.0, 2.39] + [0.0] * 200 + [0.0, 0.0, 0.0, -1.9] + [0.0] * 200 + [0.3, 0.0, 1.89]
    assert RC.classify_falls(x, rows) == [[3, 4, "edge"], [5, 3, "pole"]]  # trial 1 is before the first 200
    assert doctest.testmod(RC).failed == 0
