"""Statistics over seeds of a sweep's per-seed results, from ``scipy.stats`` (nothing hand-rolled).

* ``mean_ci95``: the Student t interval of the mean, ``mean +- t(0.975, n - 1) s / sqrt(n)``.
* ``iqm``: the interquartile mean, ``scipy.stats.trim_mean(x, 0.25)`` (the mean of the middle half).
* ``iqm_ci95``: a percentile bootstrap of the IQM (``scipy.stats.bootstrap``).
* ``paired``: per-seed differences of a method against a baseline, paired by seed.
* ``stratified_iqm``: the IQM over the runs of several scenarios, with rliable's stratified bootstrap
  (Agarwal et al. 2021): the runs are resampled within each scenario, never across. This is
  ``scipy.stats.bootstrap`` with one sample per scenario and ``paired=False``, which resamples each
  sample on its own; the statistic is the IQM of the resamples put together.

Every bootstrap draws from ``numpy.random.default_rng(BOOTSTRAP_SEED)``, made afresh for each
figure, so a report is the same every time and one figure does not depend on which came before.
The percentile method (rliable's default) is used rather than BCa, which scipy cannot compute on
data whose resamples are all equal (a method that always succeeds). An interval needs two seeds
(two runs per scenario for the stratified one); with fewer it is ``None``.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy import stats

CONFIDENCE = 0.95
BOOTSTRAP_SEED = 0
BOOTSTRAP_RESAMPLES = 10_000

#: What summary.json and ``kth report --json`` say about the figures (``statistics``).
DESCRIPTION = {
    "confidence": CONFIDENCE,
    "mean_ci": "Student t interval over seeds (scipy.stats.t)",
    "iqm": "scipy.stats.trim_mean(x, 0.25)",
    "iqm_ci": "percentile bootstrap over seeds (scipy.stats.bootstrap)",
    "across_scenarios": "IQM of all runs; stratified percentile bootstrap (runs resampled within each scenario)",
    "probability_of_improvement": "P(X > Y) + P(X = Y) / 2 over all pairs of runs (Mann-Whitney U / (n m))",
    "bootstrap_seed": BOOTSTRAP_SEED,
    "bootstrap_resamples": BOOTSTRAP_RESAMPLES,
}


def _interval(lo: float, hi: float) -> list[float]:
    return [float(lo), float(hi)]


def mean_ci95(x: Sequence[float]) -> list[float] | None:
    """[lo, hi] of the t interval of the mean of ``x``; None for fewer than two values."""
    x = np.asarray(x, dtype=np.float64)
    if x.size < 2:
        return None
    half = stats.t.ppf(0.5 + CONFIDENCE / 2, x.size - 1) * x.std(ddof=1) / np.sqrt(x.size)
    return _interval(x.mean() - half, x.mean() + half)


def mean_ci95_columns(grid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mean, lo, hi) of the t interval per column of ``grid`` (seeds x points); lo = hi = mean for one seed."""
    grid = np.asarray(grid, dtype=np.float64)
    mean = grid.mean(0)
    n = grid.shape[0]
    if n < 2:
        return mean, mean, mean
    half = stats.t.ppf(0.5 + CONFIDENCE / 2, n - 1) * grid.std(0, ddof=1) / np.sqrt(n)
    return mean, mean - half, mean + half


def iqm(x: Sequence[float]) -> float:
    """The interquartile mean of ``x``."""
    return float(stats.trim_mean(np.asarray(x, dtype=np.float64), 0.25))


def _iqm_of(*samples: np.ndarray, axis: int = -1) -> np.ndarray:
    """IQM of the samples put together along ``axis`` (vectorised, as scipy.stats.bootstrap calls it)."""
    return stats.trim_mean(np.concatenate(samples, axis=axis), 0.25, axis=axis)


def _bootstrap(samples: tuple[np.ndarray, ...]) -> list[float]:
    res = stats.bootstrap(samples, _iqm_of, n_resamples=BOOTSTRAP_RESAMPLES, confidence_level=CONFIDENCE,
                          method="percentile", paired=False, vectorized=True,
                          rng=np.random.default_rng(BOOTSTRAP_SEED))
    return _interval(res.confidence_interval.low, res.confidence_interval.high)


def iqm_ci95(x: Sequence[float]) -> list[float] | None:
    """[lo, hi] of the percentile bootstrap of the IQM over ``x``; None for fewer than two values."""
    x = np.asarray(x, dtype=np.float64)
    return _bootstrap((x,)) if x.size >= 2 else None


def describe(x: Sequence[float], name: str) -> dict:
    """``<name>_ci95``, ``<name>_iqm`` and ``<name>_iqm_ci95`` of per-seed values ``x``."""
    return {f"{name}_ci95": mean_ci95(x), f"{name}_iqm": iqm(x), f"{name}_iqm_ci95": iqm_ci95(x)}


class PairingError(ValueError):
    """Two methods' runs cannot be paired by seed."""


def probability_of_improvement(x: Sequence[float], y: Sequence[float]) -> float:
    """P(a run of x beats a run of y), ties counting one half, over all pairs of runs (rliable's definition)."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    return float(stats.mannwhitneyu(x, y).statistic / (x.size * y.size))


def paired(x: Sequence[float], seeds_x: Sequence[int], y: Sequence[float], seeds_y: Sequence[int]) -> dict:
    """A method (``x``) against a baseline (``y``), per-seed values paired by seed.

    ``mean_diff`` and its t interval ``diff_ci95`` are of the per-seed differences x - y, ``p_value`` the
    two-sided paired t-test's (None with fewer than two seeds, or all differences equal); ``wins`` is the
    number of seeds where x > y (``losses`` x < y); ``prob_improvement`` see :func:`probability_of_improvement`.
    Raises :class:`PairingError` when the two do not cover the same seeds.
    """
    sx, sy = [int(s) for s in seeds_x], [int(s) for s in seeds_y]
    if sorted(sx) != sorted(sy) or len(set(sx)) != len(sx):
        raise PairingError(f"the seeds differ ({_seeds_text(sx)} against {_seeds_text(sy)})")
    y_of = dict(zip(sy, np.asarray(y, dtype=np.float64)))
    x = np.asarray(x, dtype=np.float64)
    y = np.array([y_of[s] for s in sx])
    d = x - y
    p = stats.ttest_1samp(d, 0.0).pvalue if d.size >= 2 and np.ptp(d) > 0 else None
    return {"seeds": len(sx), "mean_diff": float(d.mean()), "diff_ci95": mean_ci95(d),
            "p_value": None if p is None else float(p), "wins": int((d > 0).sum()), "losses": int((d < 0).sum()), "prob_improvement": probability_of_improvement(x, y)}


def holm(p_values: Sequence[float]) -> list[float]:
    """Holm-Bonferroni adjusted p-values of one family of m tests, in the order given: the k-th smallest
    p (k = 1 .. m) becomes max over j <= k of min(1, (m - j + 1) p_(j)). A test survives at level alpha
    when its adjusted p is at most alpha (the family-wise error rate is then at most alpha)."""
    p = np.asarray(p_values, dtype=np.float64)
    order = np.argsort(p, kind="stable")
    m = p.size
    adjusted = np.maximum.accumulate(np.minimum(1.0, (m - np.arange(m)) * p[order]))
    out = np.empty(m)
    out[order] = adjusted
    return out.tolist()


def _seeds_text(seeds: list[int]) -> str:
    s = sorted(seeds)
    return f"{len(s)} seeds {s[0]}..{s[-1]}" if s else "no seed"


def stratified_iqm(groups: Sequence[Sequence[float]]) -> dict:
    """IQM over the runs of all ``groups`` (one per scenario) and its stratified bootstrap interval."""
    samples = tuple(np.asarray(g, dtype=np.float64) for g in groups)
    ci = _bootstrap(samples) if samples and all(s.size >= 2 for s in samples) else None
    return {"iqm": float(_iqm_of(*samples)), "iqm_ci95": ci, "runs": int(sum(s.size for s in samples)),
            "scenarios": len(samples)}
