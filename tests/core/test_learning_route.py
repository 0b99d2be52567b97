"""Algorithm 1 (route learning) on hand-computed cases, schedules, ties, state round trips."""

import dataclasses
import itertools
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from errloop.core.learning.critic import SimulatedCritic
from errloop.core.learning.grids import diamond_grid, line_grid
from errloop.core.learning.route_learning import RouteLearner, greedy_routes
from errloop.core.runtime.config import LearningConfig, parse_config

UP, DOWN = (0, 3), (0, -3)


def learner(seed=0, **params):
    g = diamond_grid(3)
    return RouteLearner(g, [UP, DOWN], LearningConfig(**params), np.random.default_rng(seed))


def qv(lr, target, a, b):
    g = lr.grid
    return lr.q[lr.target_index(target), g.index[a], g.index[b]]


def rv(lr, target, a, b):
    g = lr.grid
    return lr.r[lr.target_index(target), g.index[a], g.index[b]]


def test_errp_update_hand_computed():
    lr = learner()
    c, right = (0, 0), (1, 0)
    assert lr.update(c, right, UP, errp=True) is False
    # r = 0.9 * 0 - 1 = -1; Q = 0.3 * 0 + 0.7 * (-1 + 0.5 * 0) = -0.7
    assert rv(lr, UP, c, right) == pytest.approx(-1.0)
    assert qv(lr, UP, c, right) == pytest.approx(-0.7)
    # second ErrP on the same pair: r = 0.9 * -1 - 1 = -1.9
    # Q = 0.3 * -0.7 + 0.7 * (-1.9 + 0.5 * max_k Q((1,0), k)) with that max = 0.
    lr.update(c, right, UP, errp=True)
    assert rv(lr, UP, c, right) == pytest.approx(-1.9)
    assert qv(lr, UP, c, right) == pytest.approx(0.3 * -0.7 + 0.7 * -1.9)
    # the other target's maps are untouched
    assert not lr.q[lr.target_index(DOWN)].any() and not lr.r[lr.target_index(DOWN)].any()


def test_r_converges_to_minus_ten():
    lr = learner()
    for _ in range(200):
        lr.update((0, 0), (1, 0), UP, errp=True)
    assert rv(lr, UP, (0, 0), (1, 0)) == pytest.approx(-10.0, abs=1e-6)


def test_update_at_every_step_uses_max_over_next_neighbours():
    lr = learner()
    g = lr.grid
    t = lr.target_index(UP)
    lr.q[t, g.index[(0, 1)], g.index[(0, 2)]] = 4.0
    lr.q[t, g.index[(0, 1)], g.index[(1, 1)]] = 9.0  # the max over (0,1)'s neighbours
    lr.update((0, 0), (0, 1), UP, errp=False)
    assert qv(lr, UP, (0, 0), (0, 1)) == pytest.approx(0.7 * 0.5 * 9.0)


def test_target_reward_after_update_by_default_and_before_with_flag():
    for before, first_q in ((False, 0.0), (True, 70.0)):
        lr = learner(reward_before_update=before)
        assert lr.update((0, 2), UP, UP, errp=False) is True
        assert qv(lr, UP, (0, 2), UP) == pytest.approx(first_q)
        assert rv(lr, UP, (0, 2), UP) == 100.0
        lr.update((0, 2), UP, UP, errp=False)
        assert qv(lr, UP, (0, 2), UP) == pytest.approx(0.3 * first_q + 70.0)


def test_arrival_after_a_false_errp_still_sets_the_reward():
    lr = learner()
    lr.update((0, 2), UP, UP, errp=True)
    assert qv(lr, UP, (0, 2), UP) == pytest.approx(-0.7)
    assert rv(lr, UP, (0, 2), UP) == 100.0


def test_simple_q_learning_ignores_errps():
    lr = learner(use_errp=False)
    lr.update((0, 0), (1, 0), UP, errp=True)
    assert rv(lr, UP, (0, 0), (1, 0)) == 0.0 and qv(lr, UP, (0, 0), (1, 0)) == 0.0


def walk(lr, target, cells):
    for a, b in itertools.pairwise(cells):
        lr.update(a, b, target, errp=lr.grid.is_error(a, b, target))


def test_schedules_switch_per_target_one_way():
    lr = learner()
    p = lr.params
    assert lr.epsilon(UP) == p.epsilon_first == 0.0 and lr.gamma(UP) == p.gamma == 0.5
    detour = [(0, 0), (1, 0), (0, 0), (0, 1), (0, 2), UP]
    walk(lr, UP, detour)
    assert lr.iterations == [1, 0]
    # Q only holds penalties, no positive route yet: not the best route
    assert lr.best_found == [False, False]
    assert lr.epsilon(UP) == p.epsilon == 0.4 and lr.gamma(UP) == 0.5
    assert lr.epsilon(DOWN) == 0.0  # the other target is still in its first iteration
    straight = [(0, 0), (0, 1), (0, 2), UP]
    for _ in range(6):
        walk(lr, UP, straight)
        if lr.best_found[0]:
            break
    assert lr.best_found[0] and lr.best_route(UP) == (3.0, True)
    assert lr.epsilon(UP) == 0.2 and lr.gamma(UP) == 0.9
    # one-way: spoiling the route does not switch back
    t = lr.target_index(UP)
    lr.q[t] = -lr.q[t]
    walk(lr, UP, straight)
    assert lr.epsilon(UP) == 0.2 and lr.gamma(UP) == 0.9
    assert lr.epsilon(DOWN) == 0.0 and lr.gamma(DOWN) == 0.5


def test_ties_broken_uniformly_at_random():
    lr = learner(seed=3)
    picks = [lr.choose((0, 0), UP) for _ in range(4000)]
    counts = {c: picks.count(c) for c in lr.grid.neighbours((0, 0))}
    assert all(900 < n < 1100 for n in counts.values()), counts
    # the argmax wins when unique, from any of the four
    lr.q[0, lr.grid.index[(0, 0)], lr.grid.index[(-1, 0)]] = 0.1
    assert {lr.choose((0, 0), UP) for _ in range(50)} == {(-1, 0)}
    first = learner(tie_break="first")
    assert {first.choose((0, 0), UP) for _ in range(50)} == {(1, 0)}


def test_epsilon_explores_uniformly():
    lr = learner(seed=4)
    lr.q[0, lr.grid.index[(0, 0)], lr.grid.index[(0, 1)]] = 5.0
    picks = [lr.choose((0, 0), UP, epsilon=0.4) for _ in range(4000)]
    # greedy 60% + a uniform 10% each
    assert 0.66 < picks.count((0, 1)) / 4000 < 0.74
    assert 0.08 < picks.count((1, 0)) / 4000 < 0.12


def test_greedy_route_length_cases():
    g = diamond_grid(3)
    up = g.index[UP]
    d = g.distances(UP)[None]
    zero = np.zeros((1, 25, 25))
    # all ties: the greedy walk is the random walk, whose exact hitting time is 115.378
    length, optimal = greedy_routes(zero, g, np.array([up]), d)
    assert length[0] == pytest.approx(115.378, abs=0.01) and not optimal[0]
    q = zero.copy()
    for a, b in [((0, 0), (0, 1)), ((0, 1), (0, 2)), ((0, 2), UP)]:
        q[0, g.index[a], g.index[b]] = 1.0
    assert greedy_routes(q, g, np.array([up]), d)[0][0] == pytest.approx(3.0)
    assert greedy_routes(q, g, np.array([up]), d)[1][0]
    # a loop between the centre and (1, 0): no route
    q = -np.ones((1, 25, 25))
    q[0, g.index[(0, 0)], g.index[(1, 0)]] = 1.0
    q[0, g.index[(1, 0)], g.index[(0, 0)]] = 1.0
    length, optimal = greedy_routes(q, g, np.array([up]), d)
    assert np.isnan(length[0]) and not optimal[0]
    # with first-maximum ties the all-zero walk is deterministic and loops: no route
    length, _ = greedy_routes(zero, g, np.array([up]), d, first=True)
    assert np.isnan(length[0])


def test_bad_input_is_named():
    lr = learner()
    with pytest.raises(ValueError, match="not a move between neighbours"):
        lr.update((0, 0), (0, 2), UP, errp=False)
    with pytest.raises(ValueError, match="not one of the learner's targets"):
        lr.choose((0, 0), (3, 0))
    with pytest.raises(ValueError, match="not a cell"):
        lr.choose((5, 5), UP)
    with pytest.raises(ValueError, match="explicit rng"):
        RouteLearner(diamond_grid(3), [UP])
    with pytest.raises(ValueError, match="start cell"):
        RouteLearner(diamond_grid(3), [(0, 0)], rng=np.random.default_rng())


def run(lr, critic, target, iterations):
    steps = []
    for _ in range(iterations):
        cell, n, done = lr.grid.start, 0, False
        while not done:
            nxt = lr.choose(cell, target)
            done = lr.update(cell, nxt, target, critic.errp(cell, nxt, target))
            cell, n = nxt, n + 1
        steps.append(n)
    return steps


def test_deterministic_for_a_seed_and_resumable_from_json():
    g = diamond_grid(3)

    def fresh(seed):
        rng = np.random.default_rng(seed)
        return RouteLearner(g, [UP, DOWN], rng=rng), SimulatedCritic(g, 0.8, rng=rng)

    a, ca = fresh(7)
    b, cb = fresh(7)
    assert run(a, ca, UP, 5) == run(b, cb, UP, 5)
    whole = run(a, ca, UP, 5)
    c, cc = fresh(99)
    state = json.loads(json.dumps(b.state_dict()))
    c.load_state_dict(state)
    assert run(c, cc, UP, 5) == whole
    other = RouteLearner(line_grid(7), [(-3, 0), (3, 0)], rng=np.random.default_rng())
    with pytest.raises(ValueError, match="state is for grid"):
        other.load_state_dict(state)


def test_learns_the_route_with_a_perfect_critic():
    g = diamond_grid(3)
    rng = np.random.default_rng(1)
    lr = RouteLearner(g, [UP], rng=rng)
    steps = run(lr, SimulatedCritic(g, 1.0, rng=rng), UP, 15)
    assert lr.best_found[0] and np.mean(steps[-5:]) < 6


def test_learning_config_flags_parse_and_validate():
    cfg = parse_config('[learning]\nreward_before_update = true\nswitch_reward_sign = "listing"\n'
                       'tie_break = "first"\nuse_errp = false\n').learning
    assert cfg.reward_before_update and cfg.switch_reward_sign == "listing"
    assert cfg.tie_break == "first" and not cfg.use_errp
    defaults = LearningConfig()
    assert (defaults.reward_before_update, defaults.switch_reward_sign, defaults.tie_break,
            defaults.epsilon_first, defaults.gamma_target_learning) == (False, "text", "random",
                                                                         0.0, 0.9)
    with pytest.raises(ValueError, match="switch_reward_sign"):
        parse_config('[learning]\nswitch_reward_sign = "up"\n')
    assert dataclasses.asdict(defaults)  # plain data, recordable


@given(st.lists(st.tuples(st.integers(0, 24), st.integers(0, 3), st.booleans()), max_size=60),
       st.booleans(), st.booleans())
@settings(max_examples=60, deadline=None)
def test_vectorised_update_rule_equals_the_learner(moves, before, errp_on):
    """The study's batched Algorithm-1 update and RouteLearner.learn agree exactly, and r, Q
    stay within their bounds, for any sequence of moves, ErrPs and arrivals."""
    from errloop.sims.study.simulation import Condition, StudySettings, _Batch

    params = LearningConfig(reward_before_update=before, use_errp=errp_on)
    g = diamond_grid(3)
    lr = RouteLearner(g, [UP, DOWN], params, np.random.default_rng(0))
    batch = _Batch([Condition("c", use_errp=errp_on)], np.array([0]),
                   StudySettings(learning=dataclasses.replace(params, use_errp=True)),
                   np.random.default_rng(0))
    one = np.array([0])
    for cell, k, errp in moves:
        nbrs = lr.neighbour_indices[cell]
        nxt = int(nbrs[k % len(nbrs)])
        t = int(k % 2)
        arrived = nxt == g.index[lr.targets[t]]
        gamma = 0.5 if k < 2 else 0.9
        lr.learn(t, cell, nxt, errp, gamma, arrived)
        batch.learn(one, np.array([t]), np.array([cell]), np.array([nxt]),
                    np.array([errp and errp_on]), gamma, np.array([arrived]))
    assert np.array_equal(batch.q[0], lr.q) and np.array_equal(batch.r[0], lr.r)
    assert lr.r.min() >= -10.0 and lr.r.max() <= 100.0
    assert np.abs(lr.q).max() <= 100.0 / (1 - 0.9) + 1e-9


def test_for_session_uses_the_testing_grid_and_learning_parameters():
    cfg = parse_config('[testing]\ngrid_radius = 4\ntargets = "horizontal"\n'
                       '[learning]\nalpha = 0.5\n')
    lr = RouteLearner.for_session(cfg, np.random.default_rng(0))
    assert len(lr.grid) == 41 and lr.targets == ((-4, 0), (4, 0)) and lr.params.alpha == 0.5
    assert lr.optimum((4, 0)) == 4
