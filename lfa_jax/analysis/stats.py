"""The statistics of the paper's tables, as small pure functions over numpy arrays.

* `describe(x)`: n, mean, sample std (ddof=1) and the 95% t confidence interval of the mean.
* `paired_test(a, b)`: paired t-test by seed (scipy.stats.ttest_rel, two-sided), the 95% t
  interval of the mean difference a - b, and Cohen's d for paired samples.
* `cohens_d_paired(a, b)`: d_z = mean(a - b) / std(a - b, ddof=1), the standardised mean
  difference of paired samples (Cohen 1988, the "d_z" variant; positive when a > b).
* `bonferroni(p, m)`: min(1, m * p), for m comparisons against the same reference.
* `iqm(scores)`: the interquartile mean, the 25% trimmed mean over all runs and tasks
  (scipy.stats.trim_mean(scores, 0.25, axis=None), as rliable's `aggregate_iqm`).
* `stratified_bootstrap_ci(scores, func)`: the percentile bootstrap interval of `func`
  with runs resampled with replacement within each task (rliable's `StratifiedBootstrap`
  with task_bootstrap=False, method 'percentile'; Agarwal et al. 2021). Written here
  because rliable 1.2 does not import beside pandas 3 (its arch dependency fails); with
  one task it is the plain bootstrap over seeds.
* `mean_band(grid)`: mean and 95% t half-width over runs at each step, for curve bands.

Every function returns nan where its sample is too small (a std or a t-test needs n >= 2).
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np
from scipy import stats as sps

CONFIDENCE = 0.95


class Description(NamedTuple):
  n: int
  mean: float
  std: float  # sample std, ddof=1
  ci_low: float  # t interval of the mean
  ci_high: float


class PairedTest(NamedTuple):
  n: int
  mean_diff: float  # mean of a - b
  t: float
  p: float  # two-sided
  df: int
  ci_low: float  # t interval of the mean difference
  ci_high: float
  d: float  # Cohen's d_z


def _vector(x) -> np.ndarray:
  x = np.asarray(x, np.float64)
  if x.ndim != 1:
    raise ValueError(f"expected a 1-d sample, got shape {x.shape}")
  return x


def t_interval(x, confidence: float = CONFIDENCE) -> tuple[float, float]:
  """The t confidence interval of the mean of `x` (nan for n < 2)."""
  x = _vector(x)
  n = x.size
  if n < 2:
    return float("nan"), float("nan")
  sem = x.std(ddof=1) / np.sqrt(n)
  if sem == 0:
    return float(x.mean()), float(x.mean())
  lo, hi = sps.t.interval(confidence, n - 1, loc=x.mean(), scale=sem)
  return float(lo), float(hi)


def describe(x, confidence: float = CONFIDENCE) -> Description:
  x = _vector(x)
  n = x.size
  mean = float(x.mean()) if n else float("nan")
  std = float(x.std(ddof=1)) if n >= 2 else float("nan")
  return Description(n, mean, std, *t_interval(x, confidence))


def cohens_d_paired(a, b) -> float:
  """d_z = mean(a - b) / std(a - b, ddof=1); nan for n < 2 or zero spread of the differences."""
  d = _vector(a) - _vector(b)
  if d.size < 2:
    return float("nan")
  sd = d.std(ddof=1)
  return float(d.mean() / sd) if sd > 0 else float("nan")


def paired_test(a, b, confidence: float = CONFIDENCE) -> PairedTest:
  """Paired two-sided t-test of a against b (same seeds in the same order)."""
  a, b = _vector(a), _vector(b)
  if a.shape != b.shape:
    raise ValueError(f"paired samples need the same length, got {a.size} and {b.size}")
  n = a.size
  diff = a - b
  if n < 2:
    nan = float("nan")
    return PairedTest(n, float(diff.mean()) if n else nan, nan, nan, max(n - 1, 0), nan, nan, nan)
  res = sps.ttest_rel(a, b)
  lo, hi = t_interval(diff, confidence)
  return PairedTest(n, float(diff.mean()), float(res.statistic), float(res.pvalue), n - 1, lo, hi,
                    cohens_d_paired(a, b))


def bonferroni(p: float, m: int) -> float:
  """Bonferroni-adjusted p-value for m comparisons (capped at 1; nan stays nan)."""
  if m < 1:
    raise ValueError(f"need at least one comparison, got m={m}")
  return float(min(1.0, p * m)) if np.isfinite(p) else float("nan")


def iqm(scores) -> float:
  """Interquartile mean over all entries: the mean of the middle 50% after sorting."""
  scores = np.asarray(scores, np.float64)
  if scores.size == 0:
    return float("nan")
  return float(sps.trim_mean(scores, proportiontocut=0.25, axis=None))


def _iqm_rows(samples: np.ndarray) -> np.ndarray:
  return sps.trim_mean(samples, proportiontocut=0.25, axis=1)


def stratified_bootstrap_ci(scores, func: Callable | None = None, reps: int = 50_000,
                            confidence: float = CONFIDENCE, seed: int = 0) -> tuple[float, float]:
  """Percentile bootstrap interval of `func(scores)` with runs resampled within each task.

  scores [runs] or [runs, tasks]. `func` maps [reps, runs * tasks] resampled scores to [reps]
  estimates (default: the IQM of each row). The resampling is drawn from
  numpy's Generator(seed), so a report is reproducible.
  """
  scores = np.asarray(scores, np.float64)
  if scores.ndim == 1:
    scores = scores[:, None]
  if scores.ndim != 2:
    raise ValueError(f"scores must be [runs] or [runs, tasks], got shape {scores.shape}")
  runs, tasks = scores.shape
  if runs < 2:
    return float("nan"), float("nan")
  func = func or _iqm_rows
  rng = np.random.default_rng(seed)
  idx = rng.integers(0, runs, size=(reps, runs, tasks))
  samples = np.take_along_axis(np.broadcast_to(scores, (reps, runs, tasks)), idx, axis=1)
  estimates = np.asarray(func(samples.reshape(reps, runs * tasks)))
  alpha = 100 * (1 - confidence) / 2
  lo, hi = np.percentile(estimates, [alpha, 100 - alpha])
  return float(lo), float(hi)


def mean_band(grid, confidence: float = CONFIDENCE) -> tuple[np.ndarray, np.ndarray]:
  """grid [runs, steps] -> (mean [steps], t half-width [steps]; 0 for a single run)."""
  grid = np.asarray(grid, np.float64)
  mean = grid.mean(0)
  n = grid.shape[0]
  if n < 2:
    return mean, np.zeros_like(mean)
  half = sps.t.ppf(0.5 + confidence / 2, n - 1) * grid.std(0, ddof=1) / np.sqrt(n)
  return mean, half
