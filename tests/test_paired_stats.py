"""cofact_client.paired_stats: the paired difference on shared episodes and the stratified (pooled) difference
behind the README's pooled figures: seeded, episode-weighted, and with intervals that cover a known difference."""

import numpy as np
import pytest

from cofact_client.paired_stats import mcnemar_exact, paired_difference, stratified_difference, wilson


def synthetic(rng, n: int, p_a: float, p_b: float, first: int = 0) -> tuple[dict, dict]:
    """Two arms on the same n episodes, each episode's success drawn independently."""
    eps = range(first, first + n)
    return ({e: bool(rng.random() < p_a) for e in eps}, {e: bool(rng.random() < p_b) for e in eps})


def test_the_stratified_bootstrap_is_seeded():
    rng = np.random.default_rng(1)
    pairs = [synthetic(rng, 40, 0.3, 0.5), synthetic(rng, 25, 0.6, 0.6, first=100)]
    one, again = stratified_difference(pairs, resamples=500, seed=3), stratified_difference(pairs, resamples=500, seed=3)
    assert one == again
    other = stratified_difference(pairs, resamples=500, seed=4)
    assert other.difference == one.difference and other.ci95 != one.ci95  # only the interval is resampled


def test_the_pooled_difference_is_the_episode_weighted_mean_of_the_strata():
    rng = np.random.default_rng(2)
    pairs = [synthetic(rng, 60, 0.2, 0.7), synthetic(rng, 15, 0.8, 0.3, first=500), synthetic(rng, 30, 0.5, 0.5)]
    per = [paired_difference(a, b) for a, b in pairs]
    pooled = stratified_difference(pairs, resamples=200)
    weighted = sum(d.difference * d.episodes for d in per) / sum(d.episodes for d in per)
    assert pooled.difference == pytest.approx(weighted, abs=1e-12)
    assert pooled.difference != pytest.approx(np.mean([d.difference for d in per]))  # not the strata's plain mean
    assert (pooled.strata, pooled.episodes) == (3, 105)
    assert (pooled.only_a, pooled.only_b) == (sum(d.only_a for d in per), sum(d.only_b for d in per))
    assert pooled.p_value == mcnemar_exact(pooled.only_a, pooled.only_b)


def test_the_pooled_interval_covers_a_known_difference_and_excludes_none():
    rng = np.random.default_rng(3)
    pairs = [synthetic(rng, 200, p, p + 0.2) for p in (0.1, 0.3, 0.5)]  # b is 20 points better in every stratum
    d = stratified_difference(pairs, resamples=2000)
    assert d.ci95[0] < 0.2 < d.ci95[1] and d.ci95[0] > 0 and d.p_value < 0.05
    null = stratified_difference([synthetic(rng, 200, p, p) for p in (0.1, 0.3, 0.5)], resamples=2000)
    assert null.ci95[0] < 0 < null.ci95[1]


def test_strata_without_shared_episodes_are_left_out_and_none_at_all_is_an_error():
    rng = np.random.default_rng(4)
    a, b = synthetic(rng, 20, 0.4, 0.6)
    with_empty = stratified_difference([(a, b), ({0: True}, {1: False})], resamples=200)
    assert with_empty == stratified_difference([(a, b)], resamples=200) and with_empty.strata == 1
    with pytest.raises(ValueError, match="no episodes in common"):
        stratified_difference([({0: True}, {1: True})])


def test_the_paired_difference_and_wilson_on_a_known_case():
    a = {e: e < 5 for e in range(10)}  # 5 of 10
    b = {e: e < 8 for e in range(10)}  # 8 of 10: 3 episodes only b solved
    d = paired_difference(a, b)
    assert (d.episodes, d.difference, d.only_a, d.only_b) == (10, pytest.approx(0.3), 0, 3)
    assert d.p_value == pytest.approx(0.25) and not d.significant
    lo, hi = wilson(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-4) and hi == pytest.approx(0.9433, abs=1e-4)
