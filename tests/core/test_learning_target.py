"""Algorithm 2 (target learning) on hand-computed cases."""

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from errloop.core.learning.critic import SimulatedCritic
from errloop.core.learning.grids import diamond_grid
from errloop.core.learning.route_learning import RouteLearner
from errloop.core.learning.target_learning import TargetLearner, neighbour_means
from errloop.core.runtime.config import LearningConfig

UP, DOWN = (0, 3), (0, -3)
C, R, L, U, D = (0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)


def setup(sign="text", seed=0):
    g = diamond_grid(3)
    routes = RouteLearner(g, [UP, DOWN], LearningConfig(switch_reward_sign=sign),
                          np.random.default_rng(seed))
    i = g.index
    routes.q[0, i[C], i[U]] = 1.0              # map of UP: go up
    routes.q[1, i[C], i[D]] = 5.0              # map of DOWN: go down, up is the worst
    routes.q[1, i[C], i[U]] = -2.0
    routes.q[1, i[C], i[R]] = routes.q[1, i[C], i[L]] = -1.0
    routes.q[0, i[U], i[(0, 2)]] = 2.0
    tl = TargetLearner(routes)
    tl.start_iteration()
    tl.g = 0
    return g, routes, tl


def test_errp_switches_the_guess_with_the_text_sign():
    _g, routes, tl = setup("text")
    before_q, before_r = routes.q.copy(), routes.r.copy()
    assert tl.choose(C) == U
    assert tl.update(C, U, errp=True, at_target=False) is True
    # m_UP = mean Q_UP(C, {R, L, D}) = 0, Q_UP(C, U) = 1  -> rt(:, UP) = -1
    # m_DOWN = (-1 - 1 + 5) / 3 = 1, Q_DOWN(C, U) = -2   -> rt(:, DOWN) = +(1 - -2) = 3
    assert tl.rt == pytest.approx(np.array([[-1.0, 3.0], [-1.0, 3.0]]))
    # Qt(g, .) = 0.7 * rt(g, .) (gamma 0), the other row untouched
    assert tl.qt == pytest.approx(np.array([[-0.7, 2.1], [0.0, 0.0]]))
    assert tl.guess == DOWN
    # the guess changed: no route update on either map
    assert np.array_equal(routes.q, before_q) and np.array_equal(routes.r, before_r)


def test_listing_sign_penalises_switching_here():
    _, _, tl = setup("listing")
    assert tl.update(C, U, errp=True, at_target=False) is False
    assert tl.rt[0] == pytest.approx([-1.0, -3.0])
    assert tl.guess == UP


def test_no_errp_keeps_the_guess_and_learns_the_route_with_gamma_09():
    g, routes, tl = setup()
    assert tl.update(C, U, errp=False, at_target=False) is False
    assert not tl.rt.any() and not tl.qt.any()
    # Q_UP(C, U) = 0.3 * 1 + 0.7 * (0 + 0.9 * max_k Q_UP(U, k)) with that max = 2
    assert routes.q[0, g.index[C], g.index[U]] == pytest.approx(0.3 + 0.7 * 0.9 * 2.0)
    assert routes.r[0].sum() == 0.0


def test_errp_without_switch_updates_r_of_the_guess():
    g, routes, tl = setup("listing")
    tl.update(C, U, errp=True, at_target=False)
    assert routes.r[0, g.index[C], g.index[U]] == pytest.approx(-1.0)
    assert routes.q[0, g.index[C], g.index[U]] == pytest.approx(0.3 + 0.7 * (-1 + 0.9 * 2.0))


def test_arrival_rewards_the_persons_target_and_ends_the_iteration():
    g, routes, tl = setup()
    i = g.index
    tl.update((0, 2), UP, errp=False, at_target=True)
    assert routes.r[0, i[(0, 2)], i[UP]] == 100.0
    assert routes.q[0, i[(0, 2)], i[UP]] == 0.0  # the reward comes after the update
    assert tl.iterations == 1 and tl.steps == 1
    with pytest.raises(RuntimeError, match="start_iteration"):
        tl.choose(C)
    # arriving at DOWN while guessing UP: DOWN's r gets the reward, UP's map is only updated
    tl.start_iteration()
    tl.g = 0
    tl.update((0, -2), DOWN, errp=False, at_target=True)
    assert routes.r[1, i[(0, -2)], i[DOWN]] == 100.0
    assert routes.r[0, i[(0, -2)], i[DOWN]] == 0.0


def test_start_iteration_zeroes_and_draws_the_guess():
    _, _, tl = setup(seed=5)
    tl.update(C, U, errp=True, at_target=False)
    guesses = set()
    for _ in range(40):
        guesses.add(tl.start_iteration())
        assert not tl.qt.any() and not tl.rt.any()
    assert guesses == {UP, DOWN}


def test_neighbour_means_zero_without_other_neighbours():
    q = np.arange(8.0).reshape(2, 4)
    assert neighbour_means(q, np.array([1]), 1) == pytest.approx([0.0, 0.0])
    assert neighbour_means(q, np.array([0, 1, 3]), 1) == pytest.approx([1.5, 5.5])


def test_identifies_the_target_with_a_perfect_critic_and_resumes():
    g = diamond_grid(3)
    rng = np.random.default_rng(2)
    routes = RouteLearner(g, [UP, DOWN], rng=rng)
    critic = SimulatedCritic(g, 1.0, rng=rng)
    for it in range(30):
        target, cell, done = (UP, DOWN)[it % 2], g.start, False
        while not done:
            nxt = routes.choose(cell, target)
            done = routes.update(cell, nxt, target, critic.errp(cell, nxt, target))
            cell = nxt
    tl = TargetLearner(routes)

    def iteration(tl, person):
        tl.start_iteration()
        cell, steps, at = g.start, 0, False
        while not at:
            nxt = tl.choose(cell)
            at = nxt == person
            tl.update(cell, nxt, critic.errp(cell, nxt, person), at)
            cell, steps = nxt, steps + 1
        return steps

    steps = [iteration(tl, (UP, DOWN)[k % 2]) for k in range(20)]
    assert np.mean([s in (3, 5) for s in steps]) >= 0.9
    state = json.loads(json.dumps(tl.state_dict()))
    copy = TargetLearner(RouteLearner(g, [UP, DOWN], rng=np.random.default_rng(0)))
    copy.load_state_dict(state)
    assert np.array_equal(copy.routes.q, routes.q) and copy.iterations == 20


@given(st.lists(st.tuples(st.integers(0, 24), st.integers(0, 3), st.booleans(),
                          st.integers(0, 1)), min_size=1, max_size=40),
       st.sampled_from(["text", "listing"]), st.booleans(), st.integers(0, 2**32 - 1))
@settings(max_examples=50, deadline=None)
def test_vectorised_step_equals_the_learner(moves, sign, before, seed):
    """The study's batched Algorithm-2 step and TargetLearner.update agree exactly."""
    from errloop.sims.study.simulation import Condition, StudySettings, _Batch

    params = LearningConfig(switch_reward_sign=sign, reward_before_update=before)
    g = diamond_grid(3)
    rng = np.random.default_rng(seed)
    routes = RouteLearner(g, [UP, DOWN], params, np.random.default_rng(0))
    routes.q[:] = np.round(rng.normal(size=routes.q.shape) * 3, 1) * g.adjacency
    routes.r[:] = np.round(rng.normal(size=routes.r.shape), 1) * g.adjacency
    batch = _Batch([Condition.accuracy(1.0)], np.array([0]), StudySettings(learning=params),
                   np.random.default_rng(0))
    batch.q[0], batch.r[0] = routes.q, routes.r
    qt, rt = np.zeros((1, 2, 2)), np.zeros((1, 2, 2))
    tl = TargetLearner(routes)
    tl.start_iteration()
    guess = np.array([tl.g])
    one = np.array([0])
    for cell, k, errp, person in moves:
        nbrs = routes.neighbour_indices[cell]
        nxt = int(nbrs[k % len(nbrs)])
        at = nxt == g.index[routes.targets[person]]
        tl.update(g.cells[cell], g.cells[nxt], errp, at)
        new_g, arrived = batch.target_learn(qt, rt, one, guess, np.array([person]),
                                            np.array([cell]), np.array([nxt]), np.array([errp]))
        assert bool(arrived[0]) == at
        assert np.array_equal(batch.q[0], routes.q) and np.array_equal(batch.r[0], routes.r)
        if at:
            tl.start_iteration()
            qt[:], rt[:] = 0.0, 0.0
            guess = np.array([tl.g])
        else:
            assert np.array_equal(qt[0], tl.qt) and np.array_equal(rt[0], tl.rt)
            assert new_g[0] == tl.g
            guess = new_g
