"""Statistics for results files: Wilson intervals, paired rate differences, Pearson / Spearman with
confidence intervals."""

from __future__ import annotations

import math

import numpy as np


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score 95% interval for a binomial rate (as the paper reports)."""
    if trials <= 0:
        raise ValueError(f"wilson_interval: trials must be > 0, got {trials}")
    if not 0 <= successes <= trials:
        raise ValueError(f"wilson_interval: successes must be in [0, {trials}], got {successes}")
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def rate_row(successes: int, trials: int) -> dict:
    lo, hi = wilson_interval(successes, trials)
    return {"trials": int(trials), "successes": int(successes), "rate": successes / trials, "ci95": [lo, hi]}


def standard_error(x: np.ndarray) -> float:
    """Standard error of the mean of ``x`` [S] (nan for fewer than two values)."""
    return float(np.std(x, ddof=1) / np.sqrt(len(x))) if len(x) > 1 else float("nan")


def paired_difference(a, b, z: float = 1.959964) -> dict:
    """Mean of ``a - b`` over paired 0/1 outcomes (the same episodes under two methods) with a normal
    95% interval from the paired differences' spread; tighter than two separate Wilson intervals
    when the methods succeed on the same scenes. Also the discordant counts (a only, b only)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape or a.ndim != 1 or a.size < 2:
        raise ValueError(f"paired_difference: need two equal-length 1-D arrays of >= 2 outcomes, got {a.shape} and {b.shape}")
    d = a - b
    mean, half = float(d.mean()), z * standard_error(d)
    return {"diff": mean, "ci95": [mean - half, mean + half], "pairs": int(d.size),
            "only_first": int((d > 0).sum()), "only_second": int((d < 0).sum())}


def outcome_bits(outcomes) -> str:
    """0/1 outcomes [N] (bools or ints) as a string such as ``"0110"``, the form results files keep per
    group for paired comparisons (``pool_paired_bits``)."""
    return "".join("1" if x else "0" for x in np.asarray(outcomes).ravel())


def pool_paired_bits(pairs) -> tuple[np.ndarray, np.ndarray]:
    """Pools per-group 0/1 outcome strings into the two paired arrays ``paired_difference`` takes: ``pairs`` is
    an iterable of ``(first, second)`` strings such as ``"0110"``, one per group (e.g. one object's episodes
    under two methods, or under two bundles), each pair cut to its shorter length (the episodes both ran)."""
    first, second = [], []
    for a, b in pairs:
        n = min(len(a), len(b))
        first += [int(c) for c in a[:n]]
        second += [int(c) for c in b[:n]]
    return np.asarray(first), np.asarray(second)


def pearson(x, y) -> tuple[float, tuple[float, float]]:
    """Pearson r with a Fisher-z 95% interval."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if x.shape != y.shape or x.ndim != 1 or x.size < 4:
        raise ValueError(f"pearson: need two equal-length 1-D arrays of >= 4 values, got {x.shape} and {y.shape}")
    r = float(np.corrcoef(x, y)[0, 1])
    zr = math.atanh(max(min(r, 0.999999), -0.999999))
    half = 1.959964 / math.sqrt(x.size - 3)
    return r, (math.tanh(zr - half), math.tanh(zr + half))


def _ranks(a: np.ndarray) -> np.ndarray:
    """0-based ranks of a 1-D array, ties sharing their mean rank."""
    order = np.argsort(a, kind="stable")
    ranks = np.empty(a.size, np.float64)
    ranks[order] = np.arange(a.size)
    for v in np.unique(a):  # average ranks over ties
        m = a == v
        if m.sum() > 1:
            ranks[m] = ranks[m].mean()
    return ranks


def spearman(x, y) -> float:
    """Spearman rank correlation (Pearson r of the average ranks) of two equal-length 1-D arrays of
    >= 2 values; nan where either is constant. No interval, so fewer values than ``pearson`` needs."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if x.shape != y.shape or x.ndim != 1 or x.size < 2:
        raise ValueError(f"spearman: need two equal-length 1-D arrays of >= 2 values, got {x.shape} and {y.shape}")
    return float(np.corrcoef(_ranks(x), _ranks(y))[0, 1])
