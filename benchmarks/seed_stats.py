"""Statistics of multi-seed results, one helper for every benchmark that runs several seeds, and
the command line those benchmarks share (:func:`seed_parser`).

With 3-5 seeds a mean is at the mercy of one run; these are the robust summaries the RL
literature recommends for few runs (Agarwal et al., 2021): the median, the interquartile mean
(IQM: the mean of the middle 50%) and percentile-bootstrap confidence intervals of either.

    >>> iqm([1.0, 2.0, 3.0, 4.0, 100.0, -100.0, 2.5, 3.5])
    2.75
    >>> summary = summarize([200.0, 200.0, 122.0, 200.0, 198.0])
    >>> summary["median"], summary["iqm"], summary["n"]
    (200.0, 199.33333333333334, 5)
"""
from __future__ import annotations

import argparse
from typing import Callable, Sequence

import numpy as np

__all__ = ["iqm", "bootstrap_ci", "summarize", "first_reaching", "min_after_first", "seed_parser"]


def seed_parser(doc: str, *, out: str, trials: int | None = 10, trials_help: str | None = None,
                smoke_help: str = "CI check: 1 seed, 1 tiny trial, seconds",
                overrides_help: str = "Hydra overrides for every run, e.g. fit=paper") -> argparse.ArgumentParser:
    """``--seeds``, ``--trials``, ``--jobs``, ``--out``, ``--smoke`` and the Hydra overrides of a
    multi-seed recipe benchmark; the benchmark adds its own options to the parser returned.

        >>> seed_parser("x", out="runs/x").parse_args(["--seeds", "5", "fit=paper"]).overrides
        ['fit=paper']
    """
    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--trials", type=int, default=trials, help=trials_help)
    parser.add_argument("--jobs", type=int, default=1, help="runs in parallel processes (one torch thread each)")
    parser.add_argument("--out", default=None, help=f"run folders (default {out})")
    parser.add_argument("--smoke", action="store_true", help=smoke_help)
    parser.add_argument("overrides", nargs="*", help=overrides_help)
    return parser


def _finite(values: Sequence[float]) -> np.ndarray:
    v = np.asarray([x for x in values if x is not None], dtype=float)
    if v.size == 0 or not np.isfinite(v).all():
        raise ValueError(f"need at least one value, all finite; got {list(values)}")
    return v


def iqm(values: Sequence[float]) -> float:
    """Interquartile mean: the mean after cutting ``int(0.25 n)`` values from each end (rliable's
    definition, ``scipy.stats.trim_mean(values, 0.25)``); with fewer than 4 values, the mean."""
    v = np.sort(_finite(values))
    cut = int(0.25 * v.size)
    return float(v[cut : v.size - cut].mean())


def bootstrap_ci(values: Sequence[float], statistic: Callable[[np.ndarray], float] = np.median, *,
                 level: float = 0.95, resamples: int = 2000, seed: int = 0) -> tuple[float, float]:
    """Percentile-bootstrap interval of ``statistic`` over seeds (deterministic for a given ``seed``).

    >>> lo, hi = bootstrap_ci([1.0, 2.0, 3.0, 4.0, 5.0])
    >>> lo <= 3.0 <= hi
    True
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must lie in (0, 1), got {level}")
    v = _finite(values)
    rng = np.random.default_rng(seed)
    samples = v[rng.integers(0, v.size, size=(resamples, v.size))]
    stats = np.array([statistic(s) for s in samples])
    alpha = (1.0 - level) / 2.0
    return float(np.quantile(stats, alpha)), float(np.quantile(stats, 1.0 - alpha))


def summarize(values: Sequence[float], *, level: float = 0.95, seed: int = 0) -> dict:
    """Median and IQM with their bootstrap intervals, the interquartile range and ``n``."""
    v = _finite(values)
    q1, q3 = np.quantile(v, [0.25, 0.75])
    return {
        "n": int(v.size), "median": float(np.median(v)), "median_ci": bootstrap_ci(v, np.median, level=level, seed=seed),
        "iqm": iqm(v), "iqm_ci": bootstrap_ci(v, iqm, level=level, seed=seed), "iqr": float(q3 - q1),
    }


def first_reaching(curve: Sequence[float], target: float) -> int | None:
    """The first index at which ``curve`` reaches ``target``, or ``None``.

    >>> first_reaching([20.0, 150.0, 200.0, 180.0], 200.0), first_reaching([1.0], 2.0)
    (2, None)
    """
    return next((i for i, v in enumerate(curve) if v >= target), None)


def min_after_first(curve: Sequence[float], target: float) -> float | None:
    """The lowest value from the first time ``curve`` reaches ``target`` on (``None`` if never):
    how far a run falls back once it has solved the task.

    >>> min_after_first([20.0, 200.0, 200.0, 122.0, 200.0], 200.0), min_after_first([20.0, 150.0], 200.0)
    (122.0, None)
    """
    first = first_reaching(curve, target)
    return None if first is None else float(min(curve[first:]))
