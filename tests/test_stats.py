"""The one statistics module (coworld_rl.stats) and its four callers, checked against plain loop implementations."""

import numpy as np
import pytest

from coworld_rl import stats


def _clustered_sample(rng, n_clusters=30, size=3, mu=0.5):
    """Scores with a shared per-cluster effect (scenes of one episode are correlated): ``(values, clusters)``."""
    effect = rng.normal(0, 0.2, n_clusters)
    clusters = np.repeat(np.arange(n_clusters), size)
    return mu + effect[clusters] + rng.normal(0, 0.05, len(clusters)), clusters


def _naive_percentile(reps, level=0.95):
    q = (1 - level) / 2
    return float(np.quantile(reps, q)), float(np.quantile(reps, 1 - q))


def _naive_cluster_means(x, clusters, draw):
    """``(S, R)``: per seed, the mean over the scenes of the drawn clusters, concatenated whole."""
    members = [np.flatnonzero(clusters == c) for c in range(int(clusters.max()) + 1)]
    out = np.empty((len(x), len(draw)))
    for r, row in enumerate(draw):
        scenes = np.concatenate([members[c] for c in row])
        out[:, r] = x[:, scenes].mean(1)
    return out


def test_clustered_interval_covers_the_true_mean_and_the_scene_bootstrap_does_not():
    rng = np.random.default_rng(0)
    trials, hit_cluster, hit_scene = 200, 0, 0
    for t in range(trials):
        v, c = _clustered_sample(rng)
        lo, hi = stats.bootstrap_ci(v, c, reps=400, rng=t)
        hit_cluster += lo <= 0.5 <= hi
        lo, hi = stats.bootstrap_ci(v, None, reps=400, rng=t)  # each scene its own cluster: ignores the correlation
        hit_scene += lo <= 0.5 <= hi
    assert 0.88 <= hit_cluster / trials <= 0.99
    assert hit_scene / trials < 0.8


def test_paired_difference_of_identical_arms_is_exactly_zero():
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 1, (3, 40))
    clusters = np.arange(40) // 4
    for paired_seeds in (True, False):
        a = x if paired_seeds else x[:1]
        d = stats.paired_difference_ci(a, a, clusters, reps=300, rng=0, paired_seeds=paired_seeds)
        assert d == {"diff": 0.0, "lo": 0.0, "hi": 0.0, "outside": False}
    rep = stats.paired_replicates(x, x, clusters, strata=(np.arange(40) // 4) % 2, reps=200, paired_seeds=True)
    assert (rep == 0).all()


def test_cluster_resampling_keeps_clusters_whole():
    rng = np.random.default_rng(2)
    sizes = rng.integers(1, 6, 12)  # uneven episodes: the per-scene mean is a ratio, not a mean of cluster means
    clusters = np.repeat(np.arange(12), sizes)
    x = rng.uniform(0, 1, (2, len(clusters)))
    draw = stats.draw_clusters(np.random.default_rng(0), 12, 50)
    assert draw.shape == (50, 12)
    for reduce in ("gather", "matmul"):
        got = stats.seed_means(x, draw, clusters, reduce=reduce)
        np.testing.assert_allclose(got, _naive_cluster_means(x, clusters, draw), rtol=1e-12)
    # string keys are clusters too; ids follow the sorted keys
    keys = [f"ep{c:02d}" for c in clusters]
    np.testing.assert_array_equal(stats.cluster_ids(keys, len(keys)), clusters)


def test_strata_keep_their_cluster_counts():
    labels = np.array(["merge"] * 3 + ["highway"] * 5 + ["merge"] * 2)
    draw = stats.draw_clusters(np.random.default_rng(3), len(labels), 200, labels)
    assert draw.shape == (200, 10)
    # columns grouped by stratum in order of first appearance: 5 merge clusters, then 5 highway clusters
    assert set(labels[draw[:, :5]].ravel()) == {"merge"} and set(labels[draw[:, 5:]].ravel()) == {"highway"}
    assert ((labels[draw] == "merge").sum(1) == 5).all()
    assert len(np.unique(draw[:, :5])) == 5  # every merge cluster is drawn somewhere
    with pytest.raises(ValueError, match="different strata"):
        stats.cluster_strata(np.array([0, 0, 1]), ["a", "b", "b"])


def test_resampling_the_seeds_widens_the_interval():
    rng = np.random.default_rng(4)
    v, c = _clustered_sample(rng)
    x = v[None] + np.array([[-0.05], [0.0], [0.05]])  # three models of one recipe
    lo_f, hi_f = stats.bootstrap_ci(x, c, reps=500, resample_seeds=False)
    lo_s, hi_s = stats.bootstrap_ci(x, c, reps=500, resample_seeds=True)
    assert hi_s - lo_s > 1.1 * (hi_f - lo_f)
    # fixed seeds: the interval of the seeds' mean, the same as one seed scoring that mean
    assert (lo_f, hi_f) == pytest.approx(stats.bootstrap_ci(x.mean(0), c, reps=500), abs=1e-12)


def test_fixed_seed_is_deterministic():
    rng = np.random.default_rng(5)
    x, c = rng.uniform(0, 1, (2, 30)), np.arange(30) // 3
    assert stats.bootstrap_ci(x, c, reps=300, rng=7) == stats.bootstrap_ci(x, c, reps=300, rng=7)
    assert stats.bootstrap_ci(x, c, reps=300, rng=7) != stats.bootstrap_ci(x, c, reps=300, rng=8)
    # one seed draws no seed indices: the generator state after the cluster draw is untouched
    g1, g2 = np.random.default_rng(0), np.random.default_rng(0)
    stats.draw_seeds(g1, 1, 100)
    assert g1.random() == g2.random()


def test_bad_input_names_the_problem():
    with pytest.raises(ValueError, match="cluster keys"):
        stats.bootstrap_ci(np.zeros(5), clusters=[0, 1])
    with pytest.raises(ValueError, match="level"):
        stats.interval(np.zeros(3), level=1.5)
    with pytest.raises(ValueError, match="different scene counts"):
        stats.paired_difference_ci(np.zeros(4), np.zeros(5))
    with pytest.raises(ValueError, match="paired seeds"):
        stats.paired_difference_ci(np.zeros((2, 4)), np.zeros((3, 4)), paired_seeds=True)
    with pytest.raises(ValueError, match="reduce"):
        stats.seed_means(np.zeros(3), np.zeros((2, 3), int), reduce="sum")


# --------------------------------------------------------------------------- the callers, against loop versions
def test_eval_interval_is_the_plain_episode_bootstrap():
    from coworld_rl.stats import cluster_bootstrap_ci

    rng = np.random.default_rng(6)
    v = rng.uniform(0, 1, 37)
    keys = [str(i // 3) for i in range(37)]
    c = np.unique(keys, return_inverse=True)[1]
    draw = np.random.default_rng(0).integers(0, c.max() + 1, (2000, c.max() + 1))
    want = _naive_percentile(_naive_cluster_means(v[None], c, draw)[0])
    assert cluster_bootstrap_ci(v, keys, 2000, 0) == pytest.approx(want, abs=1e-12)
    assert all(np.isnan(cluster_bootstrap_ci([], [])))


def test_sweep_row_and_difference_draw_episodes_then_each_rows_seeds():
    from coworld_rl.workflows.stats import diff_stats, row_stats

    rng = np.random.default_rng(7)
    a, b = rng.uniform(0, 1, (3, 30)), rng.uniform(0, 1, (2, 30))
    c = np.arange(30) // 4
    keys = [str(k) for k in c]

    def naive(xs, paired=False):
        g = np.random.default_rng(0)
        draw = g.integers(0, c.max() + 1, (500, c.max() + 1))
        seeds = [g.integers(0, len(xs[0]), (500, len(xs[0])))]
        if len(xs) == 2:
            seeds.append(seeds[0] if paired else g.integers(0, len(xs[1]), (500, len(xs[1]))))
        out = []
        for x, s in zip(xs, seeds):
            per = _naive_cluster_means(x, c, draw)  # (S, R)
            out.append(np.array([per[s[r], r].mean() for r in range(500)]))
        return out

    st = row_stats(a, reps=500, clusters=keys)
    assert (st["lo"], st["hi"]) == pytest.approx(_naive_percentile(naive([a])[0]), abs=1e-12)
    assert st["n_episodes"] == 8 and st["mean"] == pytest.approx(a.mean())
    ra, rb = naive([a, b])
    d = diff_stats(a, b, reps=500, clusters=keys)
    assert (d["lo"], d["hi"]) == pytest.approx(_naive_percentile(rb - ra), abs=1e-12)
    ra, rb = naive([a, a[::-1] + 0.01], paired=True)
    d = diff_stats(a, a[::-1] + 0.01, reps=500, clusters=keys, paired_seeds=True)
    assert (d["lo"], d["hi"]) == pytest.approx(_naive_percentile(rb - ra), abs=1e-12)


def _cl_result(name, scores, families=("highway", "merge", "roundabout")):
    from coworld_rl.eval import closed_loop as cl

    rows = [
        {"family": families[i % len(families)], "variant": "v", "seed": i, "score": float(x)}
        | {k: 0.0 for k in cl.SUMMARY_KEYS if k != "score"}
        for i, x in enumerate(scores)
    ]
    return {"planner": name, "privileged": False, "episodes_per_family": 8, "seed_start": 0, "horizon_s": 0.0}, rows


def _cl_naive(runs_scores, families, reps, seed_rng):
    """The closed-loop replicates: episodes within families from default_rng(0), then each row's seeds (S > 1)."""
    g = np.random.default_rng(0)
    fams = np.array(families)
    idx = np.concatenate(
        [g.choice(np.flatnonzero(fams == f), size=(reps, int((fams == f).sum()))) for f in dict.fromkeys(families)],
        axis=1,
    )
    x = np.asarray(runs_scores)
    per = np.array([[x[s, idx[r]].mean() for r in range(reps)] for s in range(len(x))])
    if len(x) == 1:
        return per[0]
    draw = seed_rng.integers(0, len(x), (reps, len(x)))
    return np.array([per[draw[r], r].mean() for r in range(reps)])


def test_closed_loop_intervals_resample_episodes_within_families_then_seeds():
    from coworld_rl.eval import closed_loop as cl

    rng = np.random.default_rng(8)
    s0 = rng.uniform(0, 1, 24)
    base_meta, base_rows = _cl_result("base", s0)
    fams = [r["family"] for r in base_rows]
    base = dict(base_meta, **cl.summarize(base_rows), episodes=base_rows)
    member_scores = [s0 + rng.normal(0.02 * i, 0.1, 24) for i in range(3)]
    members = []
    for i, s in enumerate(member_scores):
        meta, rows = _cl_result(f"m{i}", s)
        members.append(dict(meta, **cl.summarize(rows), episodes=rows))
    pooled = cl.pool_seeds("pooled", members, reps=300)

    want = _naive_percentile(_cl_naive([s0], fams, 300, np.random.default_rng(1)))
    got = cl.score_interval(base_rows, 300)
    assert (got["score_lo"], got["score_hi"]) == pytest.approx(want, abs=1e-12)
    want = _naive_percentile(_cl_naive(member_scores, fams, 300, np.random.default_rng(1)))
    assert (pooled["overall"]["score_lo"], pooled["overall"]["score_hi"]) == pytest.approx(want, abs=1e-12)

    # the difference: one episode draw for both rows, then b's seeds before a's from default_rng(1)
    seed_rng = np.random.default_rng(1)
    rep_b = _cl_naive(member_scores, fams, 300, seed_rng)
    rep_a = _cl_naive([s0], fams, 300, seed_rng)
    d = cl.paired_difference(base, pooled, 300)
    assert (d["lo"], d["hi"]) == pytest.approx(_naive_percentile(rep_b - rep_a), abs=1e-12)
    seed_rng = np.random.default_rng(1)
    rep_b = _cl_naive([s0], fams, 300, seed_rng)
    rep_a = _cl_naive(member_scores, fams, 300, seed_rng)
    d = cl.paired_difference(pooled, base, 300)
    assert (d["lo"], d["hi"]) == pytest.approx(_naive_percentile(rep_b - rep_a), abs=1e-12)
    two = [s0 + rng.normal(0.03, 0.1, 24) for _ in range(2)]
    pool_rows = []
    for i, s in enumerate(two):
        meta, rows = _cl_result(f"n{i}", s)
        pool_rows.append(dict(meta, **cl.summarize(rows), episodes=rows))
    pooled2 = cl.pool_seeds("pooled2", pool_rows, reps=300)
    seed_rng = np.random.default_rng(1)
    rep_b = _cl_naive(two, fams, 300, seed_rng)
    rep_a = _cl_naive(member_scores, fams, 300, seed_rng)
    d = cl.paired_difference(pooled, pooled2, 300)
    assert d["seeds"] == [3, 2] and (d["lo"], d["hi"]) == pytest.approx(_naive_percentile(rep_b - rep_a), abs=1e-12)


def test_rl_report_difference_is_the_episode_bootstrap_of_the_per_scene_gain():
    from coworld_rl.rl.report import paired_difference

    rng = np.random.default_rng(9)
    before = rng.uniform(0, 1, 40)
    after = before + rng.normal(0.02, 0.1, 40)
    c = np.arange(40) // 5
    draw = np.random.default_rng(0).integers(0, 8, (2000, 8))
    want = _naive_percentile(_naive_cluster_means((after - before)[None], c, draw)[0])
    d = paired_difference(before, after, list(c))
    assert (d["lo"], d["hi"]) == pytest.approx(want, abs=1e-12) and d["mean"] == pytest.approx((after - before).mean())
