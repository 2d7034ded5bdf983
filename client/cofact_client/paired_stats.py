"""Success-rate statistics for evaluations that reuse the same episodes: Wilson intervals for one rate,
and, for two interventions run on the same episodes (same scene, same noise seeds), the paired difference
with a bootstrap interval over episodes and McNemar's exact test on the discordant episodes."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a success rate."""
    if n == 0:
        return (float("nan"), float("nan"))
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value: under H0 each discordant episode favours either arm with p = 1/2."""
    n = only_a + only_b
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(min(only_a, only_b) + 1)) / 2**n
    return min(1.0, 2 * tail)


@dataclass
class PairedDifference:
    episodes: int
    difference: float  # success(b) - success(a), over the shared episodes
    ci95: tuple[float, float]  # bootstrap over episodes
    only_a: int  # episodes a solved and b did not
    only_b: int
    p_value: float  # McNemar's exact test

    @property
    def significant(self) -> bool:
        return self.p_value < 0.05


def paired_difference(a: dict[int, bool], b: dict[int, bool], resamples: int = 2000,
                      seed: int = 0) -> PairedDifference:
    """b against a on the episodes both ran (episode id -> success)."""
    shared = sorted(set(a) & set(b))
    if not shared:
        raise ValueError("no episodes in common")
    x = np.array([int(b[e]) - int(a[e]) for e in shared], dtype=np.float64)
    rng = np.random.default_rng(seed)
    boot = x[rng.integers(0, len(x), (resamples, len(x)))].mean(axis=1)
    only_a, only_b = int((x < 0).sum()), int((x > 0).sum())
    return PairedDifference(len(x), float(x.mean()), (float(np.quantile(boot, 0.025)), float(np.quantile(boot, 0.975))),
                            only_a, only_b, mcnemar_exact(only_a, only_b))


@dataclass
class StratifiedDifference:
    strata: int
    episodes: int
    difference: float  # episode-weighted mean of success(b) - success(a) over every stratum's shared episodes
    ci95: tuple[float, float]  # bootstrap over strata, then over episodes within each
    only_a: int
    only_b: int
    p_value: float  # exact McNemar over every stratum's discordant episodes


def stratified_difference(pairs: list[tuple[dict, dict]], resamples: int = 4000, seed: int = 0) -> StratifiedDifference:
    """b against a pooled over strata (cells, evaluation seeds), each an (a, b) pair of episode id -> success: under no
    effect every discordant episode, in whichever stratum, favours either arm with p = 1/2."""
    diffs = []
    for a, b in pairs:
        shared = sorted(set(a) & set(b))
        if shared:
            diffs.append(np.array([int(b[e]) - int(a[e]) for e in shared], dtype=np.float64))
    if not diffs:
        raise ValueError("no episodes in common")
    rng = np.random.default_rng(seed)
    boot = []
    for _ in range(resamples):
        picked = [diffs[i] for i in rng.integers(0, len(diffs), len(diffs))]
        boot.append(np.concatenate([d[rng.integers(0, len(d), len(d))] for d in picked]).mean())
    x = np.concatenate(diffs)
    only_a, only_b = int((x < 0).sum()), int((x > 0).sum())
    return StratifiedDifference(len(diffs), len(x), float(x.mean()),
                                (float(np.quantile(boot, 0.025)), float(np.quantile(boot, 0.975))), only_a, only_b,
                                mcnemar_exact(only_a, only_b))
