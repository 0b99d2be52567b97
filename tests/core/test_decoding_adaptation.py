"""The adaptive decoder: supervised and unsupervised updates, causality, exact state."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
from errp_synth import FS, MONTAGE, make_epochs, make_stream
from hypothesis import given, settings
from hypothesis import strategies as st
from sklearn.metrics import roc_auc_score

from errloop.core.decoding.adaptation import FeatureAdaptation
from errloop.core.decoding.calibration import calibrate
from errloop.core.decoding.decoders import FeatureDecoder, XdawnTangentDecoder
from errloop.core.decoding.epochs import extract_epochs
from errloop.core.decoding.online_decoder import OnlineDecoder
from errloop.core.decoding.preprocessing import preprocess_offline
from errloop.core.runtime.clock import VirtualClock
from errloop.core.runtime.events import DecoderUpdated, EventBus, EventLog

WINDOW = slice(int(0.4 * FS), int(0.4 * FS) + 204)


def _features(latency: float, n: int, seed: int, amplitude: float = 3.0):
    epochs, labels = make_epochs(n, latency=latency, amplitude=amplitude, seed=seed)
    decoder = FeatureDecoder(FS)
    return decoder, decoder.prepare(epochs[:, :, WINDOW]), labels


def _auc(decoder, X, y) -> float:
    return float(roc_auc_score(y, decoder.decision_function(X)))


def test_supervised_updates_follow_a_latency_shift():
    """Calibrated on a 0.4 s ErrP, tested on one that came 150 ms later: the labelled moves
    of route learning bring the decoder back; the frozen one stays worse."""
    static, X, y = _features(0.4, 240, seed=1)
    static.fit(X, y)
    _, X2, y2 = _features(0.55, 700, seed=2)
    learn, held = slice(0, 500), slice(500, None)
    adaptive = copy.deepcopy(static)
    adapt = FeatureAdaptation(adaptive, "supervised", forgetting=0.98)
    for x, label in zip(X2[learn], y2[learn], strict=True):
        assert adapt.update(x, bool(label)).kind == "supervised"
    before, after = _auc(static, X2[held], y2[held]), _auc(adaptive, X2[held], y2[held])
    assert after > before + 0.05, (before, after)


@settings(max_examples=40, deadline=None)
@given(c=st.floats(0.01, 3.0), seed=st.integers(0, 10_000), n=st.sampled_from([8, 880]))
def test_a_supervised_step_moves_the_margin_by_at_most_the_aggressiveness(c, seed, n):
    """PA-I with its bound on the margin change, not on the step length: one window (of the
    paper's 880 standardised features, |z|^2 ~ 880, or a few) moves its own margin by
    min(C / 2prior, hinge loss), so C binds for the paper decoder and a mislabelled window
    (an attention lapse: an error label on a window without ErrP) pulls the weights only
    that far. The earlier step, hinge loss / (|z|^2 + 1) capped at C / 2prior, always
    removed the whole loss there: C never bound."""
    rng = np.random.default_rng(seed)
    decoder = _random_paper_decoder(rng, n)
    adapt = FeatureAdaptation(decoder, "supervised", aggressiveness=c)
    for _ in range(10):
        x = decoder.mean_ + decoder.scale_ * rng.normal(size=n)
        label = bool(rng.random() < 0.3)
        y = 1.0 if label else -1.0
        margin = y * decoder.decision_function(x[None])[0]
        prior = 0.98 * adapt.error_prior + 0.02 * label
        bound = c * 0.5 / (prior if label else 1.0 - prior)
        step = adapt.update(x, label)
        moved = y * decoder.decision_function(x[None])[0] - margin
        assert step.size == pytest.approx(max(0.0, 1.0 - margin), rel=1e-9, abs=1e-12)
        assert moved == pytest.approx(min(bound, step.size), rel=1e-6, abs=1e-12)


@settings(max_examples=30, deadline=None)
@given(lam=st.floats(0.8, 0.999), seed=st.integers(0, 10_000), shift=st.floats(-5, 5))
def test_unsupervised_recentring_is_an_exponential_average(lam, seed, shift):
    rng = np.random.default_rng(seed)
    decoder = FeatureDecoder(FS)
    decoder.mean_, decoder.scale_ = rng.normal(size=6), rng.uniform(0.5, 2, 6)
    decoder.coef_, decoder.intercept_ = rng.normal(size=6), np.zeros(1)
    adapt = FeatureAdaptation(decoder, "unsupervised", forgetting=lam)
    xs = rng.normal(shift, 1.5, size=(40, 6))
    expected = decoder.mean_.copy()
    for x in xs:
        expected = lam * expected + (1 - lam) * x
        adapt.update(x, None)
    np.testing.assert_allclose(decoder.mean_, expected, rtol=1e-12, atol=1e-12)
    assert np.all(decoder.scale_ > 0)
    assert adapt.update(xs[0], True) is None  # labels are for the supervised mode


@settings(max_examples=25, deadline=None)
@given(mode=st.sampled_from(["supervised", "unsupervised", "both"]),
       seed=st.integers(0, 10_000))
def test_state_round_trips_exactly_through_json(mode, seed):
    rng = np.random.default_rng(seed)
    decoder = FeatureDecoder(FS)
    decoder.mean_, decoder.scale_ = rng.normal(size=8), rng.uniform(0.5, 2, 8)
    decoder.coef_, decoder.intercept_ = rng.normal(size=8), rng.normal(size=1)
    adapt = FeatureAdaptation(decoder, mode)
    for _ in range(20):
        adapt.update(rng.normal(size=8), None if rng.random() < 0.5 else bool(rng.random() < .3))
    clone = FeatureDecoder(FS)
    clone.set_arrays({k: np.zeros(8) for k in ("mean_", "scale_", "coef_")}
                     | {"intercept_": np.zeros(1)})
    restored = FeatureAdaptation(clone, mode)
    restored.load_state_dict(json.loads(json.dumps(adapt.state_dict())))
    probe = rng.normal(size=(5, 8))
    assert np.array_equal(clone.decision_function(probe), decoder.decision_function(probe))
    x, label = rng.normal(size=8), bool(rng.random() < 0.5)
    assert adapt.update(x, label) == restored.update(x, label)
    assert restored.state_dict() == adapt.state_dict()


@pytest.mark.parametrize("mode", ["supervised", "both"])
def test_xdawn_supervised_updates_follow_a_latency_shift(mode):
    """The xDAWN decoder's tangent-space weights learn from the labels the same way."""
    epochs, y = make_epochs(240, latency=0.4, seed=1)
    static = XdawnTangentDecoder().fit(epochs[:, :, WINDOW], y)
    epochs2, y2 = make_epochs(700, latency=0.55, seed=2)
    X2 = epochs2[:, :, WINDOW]
    adaptive = copy.deepcopy(static)
    adapt = FeatureAdaptation(adaptive, mode)
    for x, label in zip(X2[:500], y2[:500], strict=True):
        adapt.update(x, bool(label))
    before, after = _auc(static, X2[500:], y2[500:]), _auc(adaptive, X2[500:], y2[500:])
    assert after > before + 0.05, (before, after)
    restored = copy.deepcopy(static)
    FeatureAdaptation(restored, mode).load_state_dict(json.loads(json.dumps(adapt.state_dict())))
    assert np.array_equal(restored.decision_function(X2[500:]),
                          adaptive.decision_function(X2[500:]))


def test_riemannian_recentring_moves_the_reference_along_the_geodesic():
    from pyriemann.geometry.distance import distance_riemann

    epochs, y = make_epochs(120, latency=0.4, seed=3)
    decoder = XdawnTangentDecoder().fit(epochs[:, :, WINDOW], y)
    adapt = FeatureAdaptation(decoder, "unsupervised", forgetting=0.9)
    window = 2.0 * epochs[0, :, WINDOW]  # louder: a far covariance
    target = decoder._covariances(window[None])[0]
    old = decoder.reference_.copy()
    step = adapt.update(window, None)
    total = distance_riemann(old, target)
    assert distance_riemann(old, decoder.reference_) == pytest.approx(0.1 * total, rel=1e-6)
    assert distance_riemann(decoder.reference_, target) == pytest.approx(0.9 * total, rel=1e-6)
    assert step.size == pytest.approx(0.1 * total, rel=1e-6)


def test_known_modes_only():
    with pytest.raises(ValueError, match="adaptation 'sometimes'"):
        FeatureAdaptation(FeatureDecoder(FS), "sometimes")


def test_online_updates_come_after_the_decision_and_skip_lost_windows():
    """Each decision is made with the state before its own label; learn() on a trial
    without a decided window changes nothing; every update is published."""
    data, stamps, onsets, labels = make_stream(120, amplitude=1.5, seed=4)
    cut = extract_epochs(preprocess_offline(data, FS), stamps, onsets, FS, labels=labels)
    result = calibrate(cut.epochs[:60], cut.labels[:60], FS, delays=(0.4,), decoder="paper",
                       channel_names=MONTAGE)
    model = result.model
    bus, clock = EventBus(), VirtualClock()
    adapt = FeatureAdaptation(model.decoder, "supervised", aggressiveness=0.5)
    decoder = OnlineDecoder(model, bus, clock, MONTAGE, FS, adaptation=adapt)
    frozen = copy.deepcopy(model.decoder)  # the state before each label
    updates = EventLog(bus, DecoderUpdated)
    k = 60
    for i in range(0, len(data), 32):
        while k < len(onsets) and onsets[k] <= stamps[i]:
            decoder.add_onset(float(onsets[k]), k)
            k += 1
        for d in decoder.feed(data[i:i + 32], stamps[i:i + 32]):
            window = np.asarray(decoder._features[d.trial])[None]
            assert np.isclose(frozen.decision_function(window)[0], d.score, rtol=1e-12)
            decoder.learn(d.trial, bool(labels[d.trial]))
            frozen = copy.deepcopy(model.decoder)
    assert decoder.learn(10_000, True) is None
    assert [e.trial for e in updates.of_type(DecoderUpdated)] == [d.trial
                                                                 for d in decoder.decisions]
    assert adapt.updates == len(decoder.decisions) > 40


def _random_paper_decoder(rng, n):
    decoder = FeatureDecoder(FS)
    decoder.set_arrays({"mean_": rng.normal(size=n), "scale_": rng.uniform(0.5, 2, n),
                        "coef_": rng.normal(size=n), "intercept_": rng.normal(size=1)})
    return decoder


@settings(max_examples=25, deadline=None)
@given(mode=st.sampled_from(["supervised", "unsupervised", "both"]),
       seed=st.integers(0, 10_000), cuts=st.lists(st.integers(0, 30), max_size=8))
def test_compact_states_replay_to_the_exact_decoder(mode, seed, cuts):
    """Compact states taken at any moments (several updates, one, none in between), through
    JSON, replayed on the calibrated decoder give bit for bit the adapted decoder."""
    rng = np.random.default_rng(seed)
    n = 12
    calibrated = _random_paper_decoder(rng, n)
    live = copy.deepcopy(calibrated)
    adapt = FeatureAdaptation(live, mode, aggressiveness=0.5)
    states = []
    for k in range(30):
        label = None if rng.random() < 0.4 else bool(rng.random() < 0.3)
        adapt.update(rng.normal(size=n) * 3, label)
        if k in cuts:
            states.append(json.loads(json.dumps(adapt.compact_state())))
    states.append(json.loads(json.dumps(adapt.compact_state())))
    assert sum(len(s["inputs"]) for s in states) == adapt.updates  # each update exactly once
    replayed = copy.deepcopy(calibrated)
    again = FeatureAdaptation(replayed, mode, aggressiveness=0.5)
    again.replay(states)
    assert again.state_dict() == adapt.state_dict()
    probe = rng.normal(size=(4, n))
    assert np.array_equal(replayed.decision_function(probe), live.decision_function(probe))


def test_replay_refuses_inputs_that_do_not_give_the_recorded_state():
    rng = np.random.default_rng(5)
    calibrated = _random_paper_decoder(rng, 6)
    adapt = FeatureAdaptation(copy.deepcopy(calibrated), "both")
    for _ in range(5):
        adapt.update(rng.normal(size=6), True)
    state = adapt.compact_state()
    state["inputs"] = state["inputs"][:-1]  # one update's record missing
    with pytest.raises(ValueError, match="do not replay"):
        FeatureAdaptation(copy.deepcopy(calibrated), "both").replay([state])
    with pytest.raises(ValueError, match="adaptation 'both'"):
        FeatureAdaptation(copy.deepcopy(calibrated), "supervised").replay([state])


def test_xdawn_windows_replay_exactly():
    epochs, y = make_epochs(120, latency=0.4, seed=6)
    calibrated = XdawnTangentDecoder().fit(epochs[:, :, WINDOW], y)
    adapt = FeatureAdaptation(copy.deepcopy(calibrated), "both")
    for x, label in zip(epochs[:20, :, WINDOW], y[:20], strict=True):
        adapt.update(x, bool(label) if label else None)
    states = [json.loads(json.dumps(adapt.compact_state()))]
    again = FeatureAdaptation(copy.deepcopy(calibrated), "both")
    again.replay(states)
    assert again.state_dict() == adapt.state_dict()
