"""The simulation study: the paper's ranges on a fixed seed, vectorised vs scalar, parallel runs."""

import dataclasses
import itertools

import numpy as np
import pytest
from scipy import stats

from errloop.core.runtime.config import LearningConfig
from errloop.sims.study.simulation import Condition, StudySettings, run_study
from errloop.sims.study.study_report import comparison_rows, comparison_table, summarise


@pytest.fixture(scope="module")
def paper_study():
    """The default study with 200 simulations per condition (seed 0)."""
    return {s.condition.name: s for s in summarise(run_study(StudySettings(sims=200), seed=0))}


@pytest.fixture(scope="module")
def random_walks():
    """Simple Q-learning's first iteration, 1000 simulations x 2 targets."""
    settings = StudySettings(sims=1000, route_iterations=1, target_iterations=0)
    (s,) = summarise(run_study(settings, [Condition.baseline()], seed=0, chunk=1000))
    return s


def test_simple_q_learning_first_iteration_is_a_random_walk(random_walks):
    # exact: mean 115.4, median 81
    assert 105 <= random_walks.first_mean <= 126
    assert 72 <= random_walks.first_median <= 90


def test_route_learning_ranges(paper_study):
    base = paper_study["simple Q-learning"]
    p100, p80, p60 = (paper_study[f"{p}% ErrP"] for p in (100, 80, 60))
    assert p100.first_mean <= 30
    assert p100.first_sd < 0.3 * base.first_sd
    assert p80.first_mean <= 1.5 * p100.first_mean
    assert p60.first_mean < 0.6 * base.first_mean
    # at 60% steps and best route approach the optimum within about 10 iterations
    assert p60.converged_iteration is not None and p60.converged_iteration <= 12
    assert p60.steps_mean[9] <= 2 * p60.optimum and p60.route_mean[9] <= p60.optimum + 0.5
    # the learning curve falls, and the best route gets shorter than the walked steps early on
    assert p60.steps_mean[-1] < 0.2 * p60.steps_mean[0]
    assert p100.route_mean[2] < p100.steps_mean[2]
    assert all(s.capped == 0 for s in paper_study.values())


def test_target_learning_ranges(paper_study):
    p100, p80, p60 = (paper_study[f"{p}% ErrP"] for p in (100, 80, 60))
    assert p100.target_optimal_share >= 0.9
    assert 6.0 <= p80.target_mean <= 8.5
    assert 12.0 <= p60.target_mean <= 17.0
    assert 65.0 <= p60.target_correct <= 78.0
    assert np.isnan(paper_study["simple Q-learning"].target_mean)


def test_comparison_table_flags_what_differs(paper_study):
    summaries = list(paper_study.values())
    rows = {(r["condition"], r["quantity"]): r for r in comparison_rows(summaries)}
    assert rows[("100% ErrP", "route: 1st iteration, mean ± SD steps")]["paper"] == "~20"
    table = comparison_table(summaries)
    assert "| 60% ErrP | target: % correct-guess steps | ~70% |" in table
    if any(r["agrees"] == "no" for r in rows.values()):
        assert "README.md" in table


SMALL = StudySettings(sims=60, route_iterations=6, target_iterations=8)
CONDITIONS = [Condition.accuracy(0.8), Condition.accuracy(0.6, error_rate=0.9),
              Condition.baseline()]


@pytest.fixture(scope="module")
def both_engines():
    return (run_study(SMALL, CONDITIONS, seed=1),
            run_study(SMALL, CONDITIONS, seed=2, engine="scalar"))


def test_vectorised_and_scalar_agree_statistically(both_engines):
    vec, sca = (r.results for r in both_engines)
    for c in range(len(CONDITIONS)):
        a, b = vec.condition == c, sca.condition == c
        for x, y in ((vec.route_steps[a, :, 0], sca.route_steps[a, :, 0]),
                     (vec.route_steps[a].sum(axis=(1, 2)), sca.route_steps[b].sum(axis=(1, 2))),
                     (np.nan_to_num(vec.route_best[a, :, 2], nan=999),
                      np.nan_to_num(sca.route_best[b, :, 2], nan=999))):
            assert stats.mannwhitneyu(x.ravel(), y.ravel()).pvalue > 1e-3
        if CONDITIONS[c].use_errp:
            x, y = vec.target_steps[a], sca.target_steps[b]
            assert stats.mannwhitneyu(x.ravel(), y.ravel()).pvalue > 1e-3
            share = [r.target_correct[m].sum() / r.target_steps[m].sum()
                     for r, m in ((vec, a), (sca, b))]
            assert abs(share[0] - share[1]) < 0.06


def test_vectorised_equals_scalar_exactly_when_nothing_is_random():
    """First-maximum ties, no exploration and a perfect critic leave no random draw in route
    learning: both engines must then walk the very same steps."""
    learning = LearningConfig(tie_break="first", epsilon=0.0, epsilon_after_best=0.0)
    for targets, sign in (("vertical", False), ("horizontal", True)):
        settings = StudySettings(sims=2, route_iterations=8, target_iterations=0,
                                 targets=targets,
                                 learning=dataclasses.replace(learning,
                                                              reward_before_update=sign))
        conds = [Condition.accuracy(1.0)]
        vec = run_study(settings, conds, seed=0).results
        sca = run_study(settings, conds, seed=5, engine="scalar").results
        assert np.array_equal(vec.route_steps, sca.route_steps)
        assert np.array_equal(vec.route_best, sca.route_best, equal_nan=True)
    # the four tips' first iterations: 21, 41 (vertical), 13, 3 (horizontal); mean 19.5
    assert vec.route_steps[0, :, 0].tolist() == [13, 3]


def test_same_seed_same_numbers_whatever_the_workers():
    settings = StudySettings(sims=12, route_iterations=4, target_iterations=3)
    ticks = []
    one = run_study(settings, seed=4, chunk=5, progress=lambda k, n: ticks.append((k, n)))
    total = 4 * 12 * 2 * 4 + 3 * 12 * 3
    assert ticks[-1] == (total, total) and len(ticks) > 10
    assert all(a[0] < b[0] for a, b in itertools.pairwise(ticks))
    two = run_study(settings, seed=4, chunk=5, n_jobs=2)
    for f in dataclasses.fields(one.results):
        assert np.array_equal(getattr(one.results, f.name), getattr(two.results, f.name),
                              equal_nan=True)
    assert np.array_equal(one.sim, two.sim)
    other = run_study(settings, seed=5, chunk=5)
    assert not np.array_equal(one.results.route_steps, other.results.route_steps)


@pytest.mark.timeout(180)
def test_runs_on_a_dask_cluster_on_loopback():
    from dask.distributed import LocalCluster

    settings = StudySettings(sims=8, route_iterations=3, target_iterations=2)
    local = run_study(settings, seed=3, chunk=3)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, protocol="tcp",
                      host="127.0.0.1", dashboard_address=None) as cluster:
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        done = []
        remote = run_study(settings, seed=3, chunk=3, scheduler=cluster.scheduler_address,
                           progress=lambda k, n: done.append((k, n)))
    assert done[-1] == (4 * 8 * 2 * 3 + 3 * 8 * 2,) * 2  # route + target iterations
    assert np.array_equal(local.results.route_steps, remote.results.route_steps)
    assert np.array_equal(local.results.target_steps, remote.results.target_steps)


def test_bad_settings_are_named():
    with pytest.raises(ValueError, match="sims must be >= 1"):
        StudySettings(sims=0)
    with pytest.raises(ValueError, match="ErrP accuracy"):
        Condition.accuracy(1.2)
    with pytest.raises(ValueError, match="engine"):
        run_study(engine="gpu")
