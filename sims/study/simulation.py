"""The simulation study of the paper (spec §6): route and target learning with a simulated critic.

Each simulation learns the routes to both targets of the diamond (``route_iterations`` per
target, targets alternating by iteration), then runs ``target_iterations`` of target learning
(person's target drawn at random per iteration) on the route maps it learned. Conditions are
critic accuracies and the simple Q-learning baseline (no target learning: it has no ErrPs to
infer a target from).

:func:`simulate` runs a batch of simulations in lock-step with numpy (one array row per
simulation); :func:`simulate_scalar` runs the same batch through the reference learners
:class:`~errloop.core.learning.route_learning.RouteLearner` and
:class:`~errloop.core.learning.target_learning.TargetLearner`. Both return the same
:class:`SimResults`; the tests check they agree statistically. :func:`run_study` splits a
study into chunks with fixed seeds and runs them through joblib (any backend, Dask included),
so the numbers do not depend on how many workers ran them.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from errloop.core.learning.critic import SimulatedCritic, errp_bits
from errloop.core.learning.grids import Grid, diamond_grid
from errloop.core.learning.route_learning import (
    RouteLearner,
    greedy_moves,
    greedy_optimal,
    greedy_route_lengths,
)
from errloop.core.learning.target_learning import TargetLearner
from errloop.core.runtime.config import LearningConfig

__all__ = [
    "Condition",
    "SimResults",
    "StudyResult",
    "StudySettings",
    "default_conditions",
    "run_study",
    "simulate",
    "simulate_scalar",
]


@dataclass(frozen=True)
class Condition:
    """One simulated critic: per-class detection rates, or the baseline without ErrPs."""

    name: str
    correct_rate: float = 1.0
    error_rate: float = 1.0
    use_errp: bool = True

    @classmethod
    def accuracy(cls, p: float, error_rate: float | None = None) -> Condition:
        """Accuracy ``p`` for both classes (the paper's), or ``p`` for correct moves and
        ``error_rate`` for error moves."""
        for v in (p, p if error_rate is None else error_rate):
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"ErrP accuracy must be in [0, 1], got {v}")
        if error_rate is None:
            return cls(f"{p:.0%} ErrP", p, p)
        return cls(f"C {p:.0%} / E {error_rate:.0%} ErrP", p, error_rate)

    @classmethod
    def baseline(cls) -> Condition:
        return cls("simple Q-learning", 0.0, 0.0, use_errp=False)


def default_conditions() -> list[Condition]:
    """The paper's four: ErrP accuracy 100%, 80%, 60% and simple Q-learning."""
    return [Condition.accuracy(1.0), Condition.accuracy(0.8), Condition.accuracy(0.6),
            Condition.baseline()]


@dataclass(frozen=True)
class StudySettings:
    sims: int = 50
    route_iterations: int = 20
    target_iterations: int = 20
    radius: int = 3
    targets: str = "vertical"
    #: Safety net: a simulation whose iteration takes this many steps stops there.
    max_steps: int = 10_000
    learning: LearningConfig = field(default_factory=LearningConfig)

    def __post_init__(self) -> None:
        for name in ("sims", "route_iterations", "max_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.target_iterations < 0:
            raise ValueError(f"target_iterations must be >= 0, got {self.target_iterations}")
        if not self.learning.use_errp:
            raise ValueError("use_errp is set per condition in a study: simple Q-learning is "
                             "its own condition")

    def grid(self) -> Grid:
        return diamond_grid(self.radius)


@dataclass
class SimResults:
    """Per-simulation outcomes of a batch (row k = simulation k).

    ``route_steps[k, t, i]``: steps of target t's iteration i (-1 = not run: capped);
    ``route_best[k, t, i]``: best-route length after it (NaN = no route yet);
    ``target_steps/target_correct/target_person[k, i]``: steps, steps with the correct guess
    and the person's target (index) of target-learning iteration i (-1 = not run).
    """

    condition: np.ndarray
    route_steps: np.ndarray
    route_best: np.ndarray
    target_steps: np.ndarray
    target_correct: np.ndarray
    target_person: np.ndarray
    capped: np.ndarray

    @classmethod
    def empty(cls, condition: np.ndarray, n_targets: int, settings: StudySettings) -> SimResults:
        n, k, m = len(condition), settings.route_iterations, settings.target_iterations
        return cls(
            condition=np.asarray(condition, dtype=np.int64),
            route_steps=np.full((n, n_targets, k), -1, dtype=np.int64),
            route_best=np.full((n, n_targets, k), np.nan),
            target_steps=np.full((n, m), -1, dtype=np.int64),
            target_correct=np.full((n, m), -1, dtype=np.int64),
            target_person=np.full((n, m), -1, dtype=np.int64),
            capped=np.zeros(n, dtype=bool),
        )

    @classmethod
    def concatenate(cls, parts: Sequence[SimResults]) -> SimResults:
        return cls(**{f.name: np.concatenate([getattr(p, f.name) for p in parts])
                      for f in dataclasses.fields(cls)})


# ------------------------------------------------------------------------ vectorised


class _Batch:
    """Arrays shared by the vectorised phases of one batch."""

    def __init__(self, conditions: Sequence[Condition], condition: np.ndarray,
                 settings: StudySettings, rng: np.random.Generator) -> None:
        grid = settings.grid()
        self.settings, self.p, self.rng = settings, settings.learning, rng
        self.grid = grid
        targets = grid.targets(settings.targets)
        self.target_cells = np.array([grid.index[t] for t in targets])
        self.n_targets = len(targets)
        self.dist = np.stack([grid.distances(t) for t in targets])
        self.start = grid.index[grid.start]
        self.nbr = grid.neighbour_table
        self.valid = self.nbr >= 0
        self.nbr0 = np.where(self.valid, self.nbr, 0)
        #: Added to gathered Q rows: -inf where a neighbour slot is padding.
        self.pad = np.where(self.valid, 0.0, -np.inf)
        self.first = self.p.tie_break == "first"
        n, c = len(grid), len(condition)
        self.n = n
        self.q = np.zeros((c, self.n_targets, n, n))
        self.r = np.zeros((c, self.n_targets, n, n))
        # Flat views: one integer index per (sim, target, state, next state) is the fastest gather.
        self.qf, self.rf = self.q.reshape(-1), self.r.reshape(-1)
        self.correct_rate = np.array([conditions[k].correct_rate for k in condition])
        self.error_rate = np.array([conditions[k].error_rate for k in condition])
        self.use_errp = np.array([conditions[k].use_errp for k in condition])
        self.out = SimResults.empty(condition, self.n_targets, settings)

    def row(self, i: np.ndarray, t: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Flat index of Q[i, t, s, 0]."""
        return ((i * self.n_targets + t) * self.n + s) * self.n

    def choose(self, i: np.ndarray, t: np.ndarray, s: np.ndarray, eps: np.ndarray | float
               ) -> np.ndarray:
        """Step 1 of Algorithm 1 for rows ``i`` (targets ``t``, at cells ``s``)."""
        qv = self.qf[self.row(i, t, s)[:, None] + self.nbr0[s]] + self.pad[s]
        u = self.rng.random(qv.shape)
        if self.first:
            j = np.argmax(qv, axis=1)
        else:
            j = np.argmax(np.where(qv == qv.max(axis=1, keepdims=True), u, -1.0), axis=1)
        if np.any(eps > 0.0):
            anyone = np.argmax(np.where(self.valid[s], u, -1.0), axis=1)
            j = np.where(self.rng.random(len(i)) < eps, anyone, j)
        return self.nbr[s, j]

    def errp(self, i: np.ndarray, t: np.ndarray, s: np.ndarray, s2: np.ndarray) -> np.ndarray:
        wrong = self.dist[t, s2] > self.dist[t, s]
        bits = errp_bits(wrong, self.rng.random(len(i)), self.correct_rate[i], self.error_rate[i])
        return bits & self.use_errp[i]

    def learn(self, i: np.ndarray, t: np.ndarray, s: np.ndarray, s2: np.ndarray,
              errp: np.ndarray, gamma: np.ndarray | float, arrived: np.ndarray) -> None:
        """Steps 2–4 of Algorithm 1 (the same rule as ``RouteLearner.learn``)."""
        p = self.p
        k = self.row(i, t, s) + s2
        r = self.rf[k]
        r = np.where(errp, p.errp_decay * r - 1.0, r)
        if p.reward_before_update:
            r = np.where(arrived, p.target_reward, r)
        future = (self.qf[self.row(i, t, s2)[:, None] + self.nbr0[s2]] + self.pad[s2]).max(axis=1)
        self.qf[k] = (1.0 - p.alpha) * self.qf[k] + p.alpha * (r + gamma * future)
        if not p.reward_before_update:
            r = np.where(arrived, p.target_reward, r)
        self.rf[k] = r

    def target_learn(self, qt: np.ndarray, rt: np.ndarray, i: np.ndarray, g: np.ndarray,
                     pt: np.ndarray, s: np.ndarray, s2: np.ndarray, errp: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
        """One step of Algorithm 2 (the same rule as ``TargetLearner.update``) for rows ``i``
        guessing ``g`` with the person's target ``pt``; updates ``qt``/``rt`` (per row) and the
        route maps; returns the new guesses and which rows arrived at the person's target."""
        p, all_t = self.p, np.arange(self.n_targets)
        sign = 1.0 if p.switch_reward_sign == "text" else -1.0
        # Switch rewards from the neighbour means m_t of every target's map.
        others = self.valid[s] & (self.nbr[s] != s2[:, None])
        count = others.sum(axis=1)
        q_rows = self.q[i[:, None, None], all_t[None, :, None], s[:, None, None],
                        self.nbr0[s][:, None, :]]
        means = np.where(count[:, None] > 0,
                         (q_rows * others[:, None, :]).sum(axis=2) / np.maximum(count, 1)[:, None],
                         0.0)
        moved = self.q[i[:, None], all_t[None, :], s[:, None], s2[:, None]]
        is_g = all_t[None, :] == g[:, None]
        delta = np.where(is_g, -(moved - means), sign * (means - moved)) * errp[:, None]
        rt[i] += delta[:, None, :]
        future = qt[i].max(axis=2)
        row = (1.0 - p.target_alpha) * qt[i, g] + p.target_alpha * (
            rt[i, g] + p.target_gamma * future)
        qt[i, g] = row
        keep = row[np.arange(len(i)), g] == row.max(axis=1)
        new_g = np.where(keep, g, np.argmax(row, axis=1))
        arrived = s2 == self.target_cells[pt]
        kept = new_g == g
        self.learn(i[kept], g[kept], s[kept], s2[kept], errp[kept], p.gamma_target_learning,
                   arrived[kept] & (pt[kept] == g[kept]))
        rest = arrived & ~(kept & (pt == g))
        self.r[i[rest], pt[rest], s[rest], s2[rest]] = p.target_reward
        return new_g, arrived


def _route_phase(b: _Batch, progress: Callable[[int], None] | None) -> None:
    p, st, out = b.p, b.settings, b.out
    n, nt, k_max = len(out.condition), b.n_targets, st.route_iterations
    pos = np.full(n, b.start)
    overall = np.zeros(n, dtype=np.int64)  # iterations done, all targets
    steps = np.zeros(n, dtype=np.int64)
    done_t = np.zeros((n, nt), dtype=np.int64)
    best = np.zeros((n, nt), dtype=bool)
    pending = _PendingRoutes(b)
    active = np.arange(n)
    while active.size:
        i = active
        t = overall[i] % nt
        s = pos[i]
        first, found = done_t[i, t] == 0, best[i, t]
        eps = np.where(first, p.epsilon_first, np.where(found, p.epsilon_after_best, p.epsilon))
        gamma = np.where(found, p.gamma_after_best, p.gamma)
        s2 = b.choose(i, t, s, eps)
        arrived = s2 == b.target_cells[t]
        b.learn(i, t, s, s2, b.errp(i, t, s, s2), gamma, arrived)
        steps[i] += 1
        pos[i] = s2
        if arrived.any():
            e, te = i[arrived], t[arrived]
            k = done_t[e, te]
            out.route_steps[e, te, k] = steps[e]
            pending.add(b.q[e, te], e, te, k)
            look = ~best[e, te]
            if look.any():
                el, tl = e[look], te[look]
                greedy = greedy_moves(b.q[el, tl], b.grid, b.target_cells[tl], b.first)
                best[el, tl] = greedy_optimal(greedy, b.start, b.dist[tl])
            done_t[e, te] += 1
            overall[e] += 1
            steps[e] = 0
            pos[e] = b.start
            if progress is not None:
                progress(len(e))
        capped = steps[i] >= st.max_steps
        out.capped[i[capped]] = True
        active = i[(overall[i] < nt * k_max) & ~capped]
    pending.flush()


class _PendingRoutes:
    """Best-route lengths to compute, batched: one solve for thousands of Q snapshots is far
    cheaper than one per ended iteration. (The schedule switch needs only the cheap
    :func:`greedy_optimal`, at once.)"""

    LIMIT = 512

    def __init__(self, batch: _Batch) -> None:
        self.b = batch
        self.q: list[np.ndarray] = []
        self.where: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.size = 0

    def add(self, q: np.ndarray, e: np.ndarray, t: np.ndarray, k: np.ndarray) -> None:
        self.q.append(q)
        self.where.append((e, t, k))
        self.size += len(e)
        if self.size >= self.LIMIT:
            self.flush()

    def flush(self) -> None:
        if not self.q:
            return
        b = self.b
        e, t, k = (np.concatenate(parts) for parts in zip(*self.where, strict=True))
        greedy = greedy_moves(np.concatenate(self.q), b.grid, b.target_cells[t], b.first)
        lengths = greedy_route_lengths(greedy, b.start, b.target_cells[t])
        b.out.route_best[e, t, k] = lengths
        self.q, self.where, self.size = [], [], 0


def _target_phase(b: _Batch, progress: Callable[[int], None] | None) -> None:
    p, st, out, rng = b.p, b.settings, b.out, b.rng
    nt, m_max = b.n_targets, st.target_iterations
    rows = np.flatnonzero(b.use_errp & ~out.capped)
    if m_max == 0 or rows.size == 0:
        return
    n = len(out.condition)
    qt = np.zeros((n, nt, nt))
    rt = np.zeros((n, nt, nt))
    guess = np.zeros(n, dtype=np.int64)
    person = np.zeros(n, dtype=np.int64)
    pos = np.full(n, b.start)
    steps = np.zeros(n, dtype=np.int64)
    correct = np.zeros(n, dtype=np.int64)
    done = np.zeros(n, dtype=np.int64)

    def restart(e: np.ndarray) -> None:
        qt[e] = 0.0
        rt[e] = 0.0
        person[e] = rng.integers(nt, size=len(e))
        guess[e] = rng.integers(nt, size=len(e))
        pos[e] = b.start
        steps[e] = 0
        correct[e] = 0

    restart(rows)
    active = rows
    while active.size:
        i, g, pt, s = active, guess[active], person[active], pos[active]
        s2 = b.choose(i, g, s, p.epsilon_target_learning)
        errp = b.errp(i, pt, s, s2)
        correct[i] += g == pt
        new_g, arrived = b.target_learn(qt, rt, i, g, pt, s, s2, errp)
        guess[i] = new_g
        pos[i] = s2
        steps[i] += 1
        if arrived.any():
            e = i[arrived]
            k = done[e]
            out.target_steps[e, k] = steps[e]
            out.target_correct[e, k] = correct[e]
            out.target_person[e, k] = person[e]
            done[e] += 1
            restart(e)
            if progress is not None:
                progress(len(e))
        capped = steps[i] >= st.max_steps
        out.capped[i[capped]] = True
        active = i[(done[i] < m_max) & ~capped]


def simulate(
    conditions: Sequence[Condition], condition: np.ndarray, settings: StudySettings,
    rng: np.random.Generator, progress: Callable[[int], None] | None = None,
) -> SimResults:
    """Run simulations ``condition[k]`` (indices into ``conditions``) in lock-step with numpy.

    ``progress(n)`` is called with the number of iterations that just ended.
    """
    batch = _Batch(conditions, np.asarray(condition, dtype=np.int64), settings, rng)
    _route_phase(batch, progress)
    _target_phase(batch, progress)
    return batch.out


# ---------------------------------------------------------------------------- scalar


def simulate_scalar(
    conditions: Sequence[Condition], condition: np.ndarray, settings: StudySettings,
    rng: np.random.Generator, progress: Callable[[int], None] | None = None,
) -> SimResults:
    """The same study, one simulation and one step at a time through the reference learners."""
    grid = settings.grid()
    targets = grid.targets(settings.targets)
    out = SimResults.empty(np.asarray(condition), len(targets), settings)
    for k, c in enumerate(out.condition):
        cond = conditions[c]
        params = dataclasses.replace(settings.learning, use_errp=cond.use_errp)
        routes = RouteLearner(grid, targets, params, rng)
        critic = SimulatedCritic(grid, correct_rate=cond.correct_rate,
                                 error_rate=cond.error_rate, rng=rng)
        for it in range(len(targets) * settings.route_iterations):
            t = it % len(targets)
            target, cell, steps, arrived = targets[t], grid.start, 0, False
            while not arrived and steps < settings.max_steps:
                nxt = routes.choose(cell, target)
                arrived = routes.update(cell, nxt, target, critic.errp(cell, nxt, target))
                cell, steps = nxt, steps + 1
            if not arrived:
                out.capped[k] = True
                break
            i = routes.iterations[t] - 1
            out.route_steps[k, t, i] = steps
            length = routes.best_route_length(target)
            out.route_best[k, t, i] = np.nan if length is None else length
            if progress is not None:
                progress(1)
        if out.capped[k] or not cond.use_errp:
            continue
        learner = TargetLearner(routes)
        for i in range(settings.target_iterations):
            person = targets[int(rng.integers(len(targets)))]
            learner.start_iteration()
            cell, steps, correct, arrived = grid.start, 0, 0, False
            while not arrived and steps < settings.max_steps:
                correct += learner.guess == person
                nxt = learner.choose(cell)
                arrived = nxt == person
                learner.update(cell, nxt, critic.errp(cell, nxt, person), arrived)
                cell, steps = nxt, steps + 1
            if not arrived:
                out.capped[k] = True
                break
            out.target_steps[k, i] = steps
            out.target_correct[k, i] = correct
            out.target_person[k, i] = targets.index(person)
            if progress is not None:
                progress(1)
    return out


# ----------------------------------------------------------------------------- study


@dataclass
class StudyResult:
    settings: StudySettings
    conditions: list[Condition]
    seed: int
    results: SimResults
    #: Simulation number within its condition, per row of ``results``.
    sim: np.ndarray


def _chunks(n_conditions: int, sims: int, chunk: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(condition index, sim number) arrays of each chunk; each chunk holds every condition."""
    out = []
    for first in range(0, sims, chunk):
        numbers = np.arange(first, min(first + chunk, sims))
        out.append((np.repeat(np.arange(n_conditions), len(numbers)),
                    np.tile(numbers, n_conditions)))
    return out


def _iterations(conditions: list[Condition], condition: np.ndarray,
                settings: StudySettings) -> int:
    """Iterations a chunk runs (the unit of progress)."""
    n_targets = len(settings.grid().targets(settings.targets))
    with_errp = sum(conditions[c].use_errp for c in condition)
    return (len(condition) * n_targets * settings.route_iterations
            + with_errp * settings.target_iterations)


def _run_chunk(conditions: list[Condition], condition: np.ndarray, settings: StudySettings,
               seed: int, chunk: int, engine: str,
               progress: Callable[[int], None] | None = None) -> SimResults:
    run = simulate if engine == "vectorised" else simulate_scalar
    return run(conditions, condition, settings, np.random.default_rng([seed, chunk]), progress)


def run_study(
    settings: StudySettings | None = None,
    conditions: Sequence[Condition] | None = None,
    seed: int = 0,
    *,
    chunk: int = 50,
    n_jobs: int = 1,
    scheduler: str | None = None,
    engine: str = "vectorised",
    progress: Callable[[int, int], None] | None = None,
    connect_timeout: float = 30.0,
) -> StudyResult:
    """Run a whole study: every condition × ``settings.sims`` simulations.

    The sims are split into chunks of ``chunk`` (each chunk has every condition, so one
    vectorised batch covers them all), each with its own seed ``[seed, chunk number]``:
    the result is the same for any ``n_jobs``, backend or scheduler. ``n_jobs > 1`` runs the
    chunks through joblib's process pool; ``scheduler`` (``tcp://HOST:PORT``) runs them on
    that Dask cluster through joblib's Dask backend (an OSError when it cannot be reached
    within ``connect_timeout`` seconds). ``progress(done, total)`` counts iterations: as they
    end when running in this process, per finished chunk otherwise.
    """
    settings = settings or StudySettings()
    conditions = list(conditions) if conditions is not None else default_conditions()
    if not conditions:
        raise ValueError("a study needs at least one condition")
    if engine not in ("vectorised", "scalar"):
        raise ValueError(f"engine must be 'vectorised' or 'scalar', got {engine!r}")
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    chunks = _chunks(len(conditions), settings.sims, chunk)
    parts: list[SimResults] = []
    if n_jobs == 1 and scheduler is None:
        total = sum(_iterations(conditions, cond, settings) for cond, _ in chunks)
        done = 0

        def tick(n: int) -> None:
            nonlocal done
            done += n
            if progress is not None:
                progress(done, total)

        for number, (cond, _) in enumerate(chunks):
            parts.append(_run_chunk(conditions, cond, settings, seed, number, engine, tick))
    else:
        parts = _run_parallel(conditions, chunks, settings, seed, engine, n_jobs, scheduler,
                              progress, connect_timeout)
    results = SimResults.concatenate(parts)
    sim = np.concatenate([numbers for _, numbers in chunks])
    order = np.lexsort((sim, results.condition))
    results = SimResults(**{f.name: getattr(results, f.name)[order]
                            for f in dataclasses.fields(SimResults)})
    return StudyResult(settings, conditions, seed, results, sim[order])


def _run_parallel(conditions: list[Condition], chunks: list[tuple[np.ndarray, np.ndarray]],
                  settings: StudySettings, seed: int, engine: str, n_jobs: int,
                  scheduler: str | None, progress: Callable[[int, int], None] | None,
                  connect_timeout: float) -> list[SimResults]:
    import joblib

    total = sum(_iterations(conditions, cond, settings) for cond, _ in chunks)
    with contextlib.ExitStack() as stack:
        if scheduler is not None:
            from dask.distributed import Client

            stack.enter_context(Client(scheduler, timeout=connect_timeout))
            stack.enter_context(joblib.parallel_config(backend="dask"))
            n_jobs = -1
        jobs = joblib.Parallel(n_jobs=n_jobs, return_as="generator")(
            joblib.delayed(_run_chunk)(conditions, cond, settings, seed, number, engine)
            for number, (cond, _) in enumerate(chunks)
        )
        parts, done = [], 0
        for part, (cond, _) in zip(jobs, chunks, strict=True):
            parts.append(part)
            done += _iterations(conditions, cond, settings)
            if progress is not None:
                progress(done, total)
    return parts
