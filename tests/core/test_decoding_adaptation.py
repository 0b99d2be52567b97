"""The adaptive decoder: supervised and unsupervised updates, causality, exact state."""

from __future__ import annotations

import base64
import copy
import json
import zlib

import numpy as np
import pytest
from errp_synth import FS, MONTAGE, make_epochs, make_stream
from hypothesis import given, settings
from hypothesis import strategies as st
from sklearn.metrics import roc_auc_score

from errloop.core.decoding.adaptation import (
    OFFSET_TEMPERATURE,
    FeatureAdaptation,
    decode_input,
    encode_input,
)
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


def test_latency_tracking_finds_the_later_errp_and_decides_with_it():
    """Calibrated on a 0.4 s ErrP, tested on one 80 ms (20 samples) later: the offsets'
    weights move the decisions' window towards the new latency, the copy of the lowest loss
    leads, and the combined copies decide better on held-out moves than the same updates at
    the calibrated delay alone."""
    offsets = tuple(range(0, 33, 4))
    static, X, y = _features(0.4, 240, seed=1, amplitude=1.6)
    static.fit(X, y)
    epochs, y2 = make_epochs(700, latency=0.48, amplitude=1.6, seed=2)
    stacked = np.stack([static.prepare(epochs[:, :, WINDOW.start + o:WINDOW.stop + o])
                        for o in offsets], axis=1)  # (moves, offsets, features)
    learn, held = slice(0, 500), slice(500, None)
    plain, tracked = copy.deepcopy(static), copy.deepcopy(static)
    adapt_plain = FeatureAdaptation(plain, "supervised")
    adapt_tracked = FeatureAdaptation(tracked, "supervised", offsets=offsets)
    for x, label in zip(stacked[learn], y2[learn], strict=True):
        adapt_plain.update(x[0], bool(label))
        adapt_tracked.update(x, bool(label))
    assert 8 <= adapt_tracked.offset <= 28, adapt_tracked.offset
    weights = adapt_tracked.weights
    k = adapt_tracked.chosen
    assert weights.sum() == pytest.approx(1.0) and weights[k] == weights.max()
    assert weights[k] > weights[0]  # the calibrated delay counts less than the new latency's
    assert np.array_equal(tracked.coef_, adapt_tracked.coefs_[k])  # the leading copy
    combined = [adapt_tracked.decision(x) for x in stacked[held]]
    on_time = float(roc_auc_score(y2[held], combined))
    assert on_time > _auc(plain, stacked[held, 0], y2[held]) + 0.02


def test_a_decision_is_the_offsets_scores_under_their_weights():
    """The combined score is each copy's score on its own window, weighted by
    exp(-loss / T) normalised; with one offset it is the decoder's own score."""
    rng = np.random.default_rng(3)
    decoder = _random_paper_decoder(rng, 10)
    single = FeatureAdaptation(copy.deepcopy(decoder), "supervised")
    adapt = FeatureAdaptation(decoder, "both", offsets=(0, 4, 8))
    for _ in range(20):
        label = bool(rng.random() < 0.3)
        x = rng.normal(size=(3, 10)) * 3
        adapt.update(x, label)
        single.update(x[0], label)
    x = rng.normal(size=(3, 10))
    z = (x - decoder.mean_) / decoder.scale_
    scores = np.sum(z * adapt.coefs_, axis=1) + adapt.intercepts_
    w = np.exp(-adapt.losses_ / OFFSET_TEMPERATURE)
    assert adapt.decision(x) == pytest.approx(float(w @ scores / w.sum()), rel=1e-12)
    assert adapt.offset == pytest.approx(float(w @ [0, 4, 8] / w.sum()), rel=1e-12)
    assert single.decision(x[0]) == float(single.decoder.decision_function(x[:1])[0])


def test_window_offsets_are_checked():
    decoder = FeatureDecoder(FS)
    decoder.set_arrays({"mean_": np.zeros(4), "scale_": np.ones(4), "coef_": np.ones(4),
                        "intercept_": np.zeros(1)})
    with pytest.raises(ValueError, match="increasing samples from 0"):
        FeatureAdaptation(decoder, "both", offsets=(4, 8))
    with pytest.raises(ValueError, match="needs labels"):
        FeatureAdaptation(decoder, "unsupervised", offsets=(0, 4))
    with pytest.raises(ValueError, match="one per offset"):
        FeatureAdaptation(decoder, "both", offsets=(0, 4)).update(np.ones((3, 4)), True)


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


@pytest.mark.parametrize("offsets", [(0,), (0, 4, 8, 12)])
def test_online_updates_come_after_the_decision_and_skip_lost_windows(offsets):
    """Each decision is made with the state before its own label, on the windows of the
    tracked offsets under their weights then (and only once the latest offset's window is
    complete); learn() on a trial without a decided window changes nothing; every update is
    published."""
    data, stamps, onsets, labels = make_stream(120, amplitude=1.5, seed=4)
    cut = extract_epochs(preprocess_offline(data, FS), stamps, onsets, FS, labels=labels)
    result = calibrate(cut.epochs[:60], cut.labels[:60], FS, delays=(0.4,), decoder="paper",
                       channel_names=MONTAGE)
    model = result.model
    bus, clock = EventBus(), VirtualClock()
    adapt = FeatureAdaptation(model.decoder, "supervised", aggressiveness=0.5, offsets=offsets)
    decoder = OnlineDecoder(model, bus, clock, MONTAGE, FS, adaptation=adapt)
    frozen = copy.deepcopy(adapt)  # the state before each label
    updates = EventLog(bus, DecoderUpdated)
    k = 60
    for i in range(0, len(data), 32):
        while k < len(onsets) and onsets[k] <= stamps[i]:
            decoder.add_onset(float(onsets[k]), k)
            k += 1
        for d in decoder.feed(data[i:i + 32], stamps[i:i + 32]):
            windows = np.asarray(decoder._features[d.trial])
            assert windows.shape[0] == len(offsets)
            assert np.isclose(frozen.decision(windows), d.score, rtol=1e-12)
            assert d.delay == pytest.approx(0.4 + frozen.offset / FS)
            last_needed = onsets[d.trial] + 0.4 + (204 + offsets[-1] - 1) / FS
            assert stamps[min(i + 31, len(stamps) - 1)] >= last_needed - 1e-9
            update = decoder.learn(d.trial, bool(labels[d.trial]))
            assert update.offset_s == pytest.approx(adapt.offset / FS)
            frozen = copy.deepcopy(adapt)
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
       seed=st.integers(0, 10_000), cuts=st.lists(st.integers(0, 30), max_size=8),
       tracked=st.booleans())
def test_compact_states_replay_to_the_exact_decoder(mode, seed, cuts, tracked):
    """Compact states taken at any moments (several updates, one, none in between), through
    JSON, replayed on the calibrated decoder give bit for bit the adapted decoder, with or
    without tracked window offsets."""
    rng = np.random.default_rng(seed)
    n = 12
    offsets = (0, 4, 8) if tracked and mode != "unsupervised" else (0,)
    calibrated = _random_paper_decoder(rng, n)
    live = copy.deepcopy(calibrated)
    adapt = FeatureAdaptation(live, mode, aggressiveness=0.5, offsets=offsets)
    states = []
    for k in range(30):
        label = None if rng.random() < 0.4 else bool(rng.random() < 0.3)
        adapt.update(rng.normal(size=(len(offsets), n)) * 3, label)
        if k in cuts:
            states.append(json.loads(json.dumps(adapt.compact_state())))
    states.append(json.loads(json.dumps(adapt.compact_state())))
    assert sum(len(s["inputs"]) for s in states) == adapt.updates  # each update exactly once
    replayed = copy.deepcopy(calibrated)
    again = FeatureAdaptation(replayed, mode, aggressiveness=0.5, offsets=offsets)
    again.replay(states)
    assert again.state_dict() == adapt.state_dict()
    probe = rng.normal(size=(4, len(offsets), n))
    assert [again.decision(x) for x in probe] == [adapt.decision(x) for x in probe]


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


@pytest.mark.parametrize("offsets", [(0,), (0, 8, 16)])
def test_xdawn_windows_replay_exactly(offsets):
    epochs, y = make_epochs(120, latency=0.4, seed=6)
    calibrated = XdawnTangentDecoder().fit(epochs[:, :, WINDOW], y)
    adapt = FeatureAdaptation(copy.deepcopy(calibrated), "both", offsets=offsets)
    for trial, label in zip(epochs[:20], y[:20], strict=True):
        windows = np.stack([trial[:, WINDOW.start + o:WINDOW.stop + o] for o in offsets])
        adapt.update(windows, bool(label) if label else None)
    states = [json.loads(json.dumps(adapt.compact_state()))]
    again = FeatureAdaptation(copy.deepcopy(calibrated), "both", offsets=offsets)
    again.replay(states)
    assert again.state_dict() == adapt.state_dict()


def test_a_malformed_recorded_input_is_refused_before_it_is_inflated():
    """A recording's update input is read back on resume: a deflate bomb (kilobytes that
    inflate to 256 MB), a size that is not its shape's or an absurd shape is a clear
    ValueError, and nothing is inflated beyond what the shape holds."""
    good = encode_input(np.ones((5, 880)), True)
    assert np.array_equal(decode_input(good)[0], np.ones((5, 880)))
    bomb = dict(good, x=base64.b64encode(zlib.compress(bytes(1 << 28), 9)).decode())
    with pytest.raises(ValueError, match="more or less than its shape"):
        decode_input(bomb)
    with pytest.raises(ValueError, match="bytes for shape"):
        decode_input(dict(good, deflated=False))
    for shape in ([10**9, 880], [0, 880], [-5, 880]):
        with pytest.raises(ValueError, match="not a few windows"):
            decode_input(dict(good, shape=shape))
    old = {"label": None, "shape": [3], "x": base64.b64encode(np.ones(3).tobytes()).decode()}
    assert np.array_equal(decode_input(old)[0], np.ones(3))  # recordings before deflating
