"""The planner's information bound (``bhattacharyya_mi``) against the exact pairwise sum it
approximates by binning the particles."""
import torch

from dvrk_radioguide.control.bayes_planner import bhattacharyya_mi


def exact_bound(s, w):
    """-sum_i w_i log sum_j w_j exp(-(s_i - s_j)^2 / 2), by the double sum itself."""
    d = 0.5 * (s[:, None] - s[None, :]) ** 2
    return float(-(w * torch.log((w[None, :] * torch.exp(-d)).sum(1))).sum())


def entropy(w):
    return float(-(w * w.log()).sum())


def particles(p=300, seed=0):
    """Poisson reading coordinates sqrt(mu) at three candidates: most particles near the
    background's 0.58 expected counts, a fifth bright, a few very bright; uneven weights."""
    g = torch.Generator().manual_seed(seed)
    bright = torch.rand(3, p, generator=g, dtype=torch.float64) < 0.2
    mu = 0.58 + torch.where(bright, 40.0 * torch.rand(3, p, generator=g, dtype=torch.float64) ** 3,
                            0.3 * torch.rand(3, p, generator=g, dtype=torch.float64))
    w = torch.rand(p, generator=g, dtype=torch.float64) + 0.05
    return torch.sqrt(mu), w / w.sum()


def test_the_binned_bound_matches_the_exact_pairwise_sum():
    for seed in range(3):
        coord, w = particles(seed=seed)
        got = bhattacharyya_mi(coord[None], w[None], bins=128)[0]
        for c in range(3):
            want = exact_bound(coord[c], w)
            assert abs(float(got[c]) - want) < 0.02 * want + 1e-3, (seed, c)
            # a lower bound on the mutual information: never above the particles' entropy
            assert float(got[c]) <= entropy(w) + 1e-9


def test_alike_particles_are_worth_nothing_and_far_apart_ones_their_entropy():
    w = torch.full((1, 40), 1.0 / 40, dtype=torch.float64)
    alike = torch.full((1, 1, 40), 0.76, dtype=torch.float64)
    assert abs(float(bhattacharyya_mi(alike, w)[0, 0])) < 1e-9
    # readings 10 sd apart (in s, a Bhattacharyya distance of 50 nats) tell the particles apart
    apart = (1.0 + 10.0 * torch.arange(40, dtype=torch.float64)).reshape(1, 1, 40)
    assert abs(float(bhattacharyya_mi(apart, w, bins=4096)[0, 0]) - entropy(w[0])) < 0.01


def test_more_counts_are_worth_more():
    """The same particles over a longer horizon (mu x 4, s x 2) tell at least as much."""
    coord, w = particles(seed=4)
    one = bhattacharyya_mi(coord[None], w[None])[0]
    four = bhattacharyya_mi(2.0 * coord[None], w[None])[0]
    assert bool((four >= one - 1e-6).all()) and bool((four > one).any())
