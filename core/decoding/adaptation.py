"""A decoder that keeps learning during testing (the paper's future work), causally.

Two kinds of update of the paper decoder (:class:`~errloop.core.decoding.decoders.FeatureDecoder`:
standardised features, linear weights), each applied to one complete, clean window after
its decision was made, so a move is never decided by a decoder that has seen its label:

* **supervised** (route learning, the true target is known): the move's label from the task
  logic (error = the move increased the distance to the target) drives a class-balanced
  passive-aggressive step (PA-I, Crammer et al. 2006) on the hinge loss of the linear
  weights, bounded in what it does to the window's own margin: at most C / 2prior
  (``aggressiveness`` C), never more than the loss. The bound binds for the paper's 880
  standardised features (‖z‖² ≈ 880: a step bounded in length, as in plain PA-I, always
  removed the whole loss there), so one window, and above all a mislabelled one (an error
  the person did not attend to carries no ErrP), moves the weights only a little, and the
  weights follow what the labelled windows share. The class priors that balance it are
  running estimates with the forgetting factor λ, starting from the calibration's balanced
  50/50.
* **unsupervised** (target learning, no labels): the running standardisation follows the
  features' drift, mean and variance as exponentially weighted averages with the forgetting
  factor λ (memory ≈ 1 / (1 − λ) windows), so the fixed weights see re-centred features.

**Latency tracking** (``offsets``, with the supervised update): the ErrP comes later and keeps
drifting once the task changes (a 2-D judgement takes longer), and weights fitted to the
calibration's latency miss it. The adaptation keeps one copy of the weights per window offset
(``offsets``: samples after the calibrated delay, e.g. 0, 8, ..., 32 at 256 Hz for 0-125 ms),
trains every copy on its own window of each labelled move, and decides with all copies: their
scores on their own windows, averaged with exponential weights of their running class-balanced
hinge losses (forgetting ``LOSS_FORGETTING``, measured on each window before its update, so
prequential; temperature ``OFFSET_TEMPERATURE``) — the exponentially weighted average
forecaster over the offsets as experts. In offline replays of recorded sessions this beat
deciding with the single copy of lowest loss (the paper's choice of the delay by cross-
validation, made again online) by about 0.02 AUC in both conditions: the averaged copies
tolerate the move-to-move jitter of the ErrP's latency that one window misses. The decision
waits for the latest offset's window.

For the xDAWN decoder (:class:`~errloop.core.decoding.decoders.XdawnTangentDecoder`) the same two
updates act in its own geometry: the supervised step on the logistic weights over the tangent
vectors, and Riemannian re-centring — the tangent space's reference moves along the
affine-invariant geodesic towards each new covariance by 1 − λ (pyriemann).

``adaptation = "both"`` does the first during route learning and the second during target
learning. A paper-decoder update costs O(features) (a few µs for the paper's 880), an xDAWN
one a covariance and a tangent-space map: both inside the per-move budget. The whole state
is plain arrays (:meth:`FeatureAdaptation.state_dict`), so a session snapshot holds it and a
resume continues from exactly it.

A session snapshots the adaptation after every testing trial. A full state (four arrays of
the 880 features, ~70 kB of JSON) per trial would make an adaptive recording ~50 MB of
snapshots, so a trial's snapshot holds the compact state (:meth:`FeatureAdaptation.compact_state`):
the counters and the input of the update made since the previous snapshot (its window's
prepared features, float64 bytes in base64, ~9 kB). The state after any trial is the
calibrated decoder with those inputs replayed in order (:meth:`FeatureAdaptation.replay`):
the same floating-point operations on the same inputs, so a resumed session continues from
exactly the uninterrupted session's decoder.
"""

from __future__ import annotations

import base64
import math
import zlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from errloop.core.decoding.decoders import ErrPDecoder, FeatureDecoder, XdawnTangentDecoder
from errloop.core.decoding.model import ErrPModel

__all__ = ["ADAPTATIONS", "AdaptationStep", "FeatureAdaptation", "decode_input", "encode_input",
           "tracked_offsets"]

#: Values of ``[decoding] adaptation``; "none" is the paper (the decoder stays frozen).
ADAPTATIONS = ("none", "supervised", "unsupervised", "both")
_LABELLED = ("supervised", "both")  # the modes that learn from route-learning labels
#: The largest update input a recording may hold (bytes once inflated): a few windows' worth.
_MAX_INPUT_BYTES = 16 << 20

_STATE_ARRAYS = ("mean_", "scale_", "coef_", "intercept_")
_RIEMANN_ARRAYS = ("reference_", "coef_", "intercept_")
#: Forgetting factor of the running losses that weigh the window offsets (memory ~ 100
#: labelled moves: long enough not to follow every lapse, short enough to follow the drift).
LOSS_FORGETTING = 0.99
#: Temperature of the weights exp(-loss / T) that combine the offsets' scores, in units of the
#: running balanced hinge loss (~0.5-1): high enough that the copies are averaged unless one
#: clearly fits worse (offline replays: 0.2-0.5 as good as the plain mean, 0.02 — close to
#: the lowest-loss copy alone — 0.013 AUC worse).
OFFSET_TEMPERATURE = 0.2
_OWN_ARRAYS = ("var_", "coefs_", "intercepts_", "losses_")
#: Offset step (samples) for a decoder without a time step of its own (xDAWN): the paper's.
DEFAULT_TIME_STEP = 4


@dataclass(frozen=True)
class AdaptationStep:
    """One update as recorded: which kind, the label used (None unsupervised), and the
    hinge loss of the decision's score (supervised) or the standardisation's mean shift
    (unsupervised)."""

    kind: str
    label: bool | None
    size: float


class FeatureAdaptation:
    """Online supervised / unsupervised updates of a fitted paper decoder, in place."""

    def __init__(self, decoder: ErrPDecoder, mode: str, forgetting: float = 0.98,
                 aggressiveness: float = 1.0, offsets: Sequence[int] = (0,)) -> None:
        if mode not in ADAPTATIONS or mode == "none":
            raise ValueError(f"adaptation {mode!r}: expected one of {', '.join(ADAPTATIONS[1:])}")
        if not isinstance(decoder, FeatureDecoder | XdawnTangentDecoder):
            raise ValueError(f"adaptation is implemented for the paper and xDAWN decoders, "
                             f"not {decoder.name!r}")
        self._riemann = isinstance(decoder, XdawnTangentDecoder)
        if not 0.0 < forgetting < 1.0:
            raise ValueError(f"forgetting factor {forgetting}: expected 0 < λ < 1")
        offsets = tuple(int(o) for o in offsets)
        if not offsets or offsets[0] != 0 or list(offsets) != sorted(set(offsets)):
            raise ValueError(f"window offsets {offsets}: expected increasing samples from 0")
        if len(offsets) > 1 and mode not in _LABELLED:
            raise ValueError(f"latency tracking needs labels; adaptation {mode!r} has none")
        self.decoder = decoder
        self.mode = mode
        self.offsets = offsets
        #: one copy of the weights per offset; the decoder's own are the leading copy's
        self.coefs_ = np.repeat(np.asarray(decoder.coef_, dtype=float)[None], len(offsets), 0)
        self.intercepts_ = np.full(len(offsets), float(decoder.intercept_[0]))
        self.losses_ = np.zeros(len(offsets))
        self.chosen = 0
        self.forgetting = float(forgetting)
        self.aggressiveness = float(aggressiveness)
        self.var_ = np.zeros(0) if self._riemann else decoder.scale_**2
        self.error_prior = 0.5
        self.updates = 0
        #: inputs of the updates made since the last compact state (see compact_state)
        self._journal: list[tuple[np.ndarray, bool | None]] = []

    @property
    def weights(self) -> np.ndarray:
        """How much each offset's copy counts in a decision (sums to 1): exponential weights
        of the running losses; ``chosen`` is the copy of the lowest loss, the heaviest."""
        w = np.exp(-(self.losses_ - self.losses_.min()) / OFFSET_TEMPERATURE)
        return w / w.sum()

    @property
    def offset(self) -> float:
        """The window offset (samples after the calibrated delay) decisions follow now: the
        offsets' mean under the weights."""
        return float(self.weights @ np.asarray(self.offsets, dtype=float))

    def decision(self, features: np.ndarray) -> float:
        """The adapted decoder's score of one move (> 0: error) from its prepared features,
        one row per offset: each copy's score on its own window, combined with the weights
        (one offset: the decoder's own score, bit for bit)."""
        x = self._rows(features)
        if len(self.offsets) == 1:
            return float(self.decoder.decision_function(x)[0])
        return float(self.weights @ self._scores(self._vectors(x)))

    def _scores(self, z: np.ndarray) -> np.ndarray:
        """Each offset's copy's score on its own row of ``z``."""
        return np.einsum("kd,kd->k", z, self.coefs_) + self.intercepts_

    def _rows(self, features: np.ndarray) -> np.ndarray:
        x = np.asarray(features, dtype=float)
        x = x if x.ndim == (3 if self._riemann else 2) else x[None]  # one row per offset
        if len(x) != len(self.offsets):
            raise ValueError(f"features of {len(x)} window(s), expected one per offset "
                             f"({len(self.offsets)})")
        return x

    def applies(self, labelled: bool) -> bool:
        """Whether a window with (route learning) or without (target learning) a label is
        used by this mode."""
        if labelled:
            return self.mode in _LABELLED
        return self.mode in ("unsupervised", "both")

    def update(self, features: np.ndarray, label: bool | None) -> AdaptationStep | None:
        """Learn from one decided move's prepared features, one row per offset (a single
        offset's may come without that axis; label None: unlabelled); None when this mode
        does not use such a window."""
        if not self.applies(label is not None):
            return None
        x = self._rows(features)
        step = (self._supervised(x, bool(label)) if label is not None
                else self._unsupervised(x[self.chosen]))  # shared: on the leading window
        self.updates += 1
        self._journal.append((x.copy(), None if label is None else bool(label)))  # encoded later
        return step

    def _supervised(self, x: np.ndarray, is_error: bool) -> AdaptationStep:
        """One PA step of every offset's weights on its own window; then the running balanced
        losses (which weigh the copies in decisions) take this window's. The step's size is
        the hinge loss of the score that decided (the copies' under their weights)."""
        d, lam = self.decoder, self.forgetting
        self.error_prior = lam * self.error_prior + (1.0 - lam) * float(is_error)
        prior = self.error_prior if is_error else 1.0 - self.error_prior
        y = 1.0 if is_error else -1.0
        z = self._vectors(x)
        scores = self._scores(z)
        losses = np.maximum(0.0, 1.0 - y * scores)
        loss = (float(losses[0]) if len(self.offsets) == 1
                else max(0.0, 1.0 - y * float(self.weights @ scores)))
        # the margin on each window moves by tau (|z|^2 + 1): at most C / 2prior
        bound = self.aggressiveness * 0.5 / max(prior, 1e-3)
        tau = np.minimum(bound, losses) / (np.einsum("kd,kd->k", z, z) + 1.0)
        self.coefs_ = self.coefs_ + (tau * y)[:, None] * z
        self.intercepts_ = self.intercepts_ + tau * y
        if len(self.offsets) > 1:
            self.losses_ = (LOSS_FORGETTING * self.losses_
                            + (1.0 - LOSS_FORGETTING) * losses * 0.5 / max(prior, 1e-3))
            self.chosen = int(np.argmin(self.losses_))
        d.coef_ = self.coefs_[self.chosen].copy()  # the leading copy (one offset: the copy)
        d.intercept_ = np.array([self.intercepts_[self.chosen]])
        return AdaptationStep("supervised", is_error, loss)

    def _vectors(self, x: np.ndarray) -> np.ndarray:
        """What the linear weights act on, a row per offset: standardised features, or
        tangent vectors of the windows."""
        d = self.decoder
        if self._riemann:
            return d.tangent_features(x)
        return (x - d.mean_) / d.scale_

    def _recentre_riemann(self, x: np.ndarray) -> AdaptationStep:
        from pyriemann.geometry.distance import distance_riemann
        from pyriemann.geometry.geodesic import geodesic_riemann

        d = self.decoder
        old = d.reference_
        d.reference_ = geodesic_riemann(old, d._covariances(x[None])[0], 1.0 - self.forgetting)
        return AdaptationStep("unsupervised", None, float(distance_riemann(old, d.reference_)))

    def _unsupervised(self, x: np.ndarray) -> AdaptationStep:
        if self._riemann:
            return self._recentre_riemann(x)
        d, lam = self.decoder, self.forgetting
        old = d.mean_
        mean = lam * old + (1.0 - lam) * x
        self.var_ = lam * self.var_ + (1.0 - lam) * (x - old) * (x - mean)
        d.mean_ = mean
        d.scale_ = np.sqrt(np.maximum(self.var_, 1e-12))
        return AdaptationStep("unsupervised", None,
                              float(np.linalg.norm((mean - old) / d.scale_)))

    # ----------------------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Any]:
        """The decoder's current arrays and the running statistics, JSON-able (exact floats)."""
        d = self.decoder
        arrays = {k: getattr(d, k) for k in self._names()} | {
            k: getattr(self, k) for k in _OWN_ARRAYS}
        return {"mode": self.mode, "error_prior": self.error_prior, "updates": self.updates,
                "offsets": list(self.offsets), "chosen": self.chosen,
                "arrays": {k: np.asarray(v, dtype=float).tolist() for k, v in arrays.items()}}

    def compact_state(self) -> dict[str, Any]:
        """The counters and the inputs of the updates made since the previous compact state
        (consumed: each update is in exactly one compact state). The calibrated decoder with
        every compact state's inputs replayed in order is this adaptation."""
        journal, self._journal = self._journal, []
        return {"mode": self.mode, "error_prior": self.error_prior, "updates": self.updates,
                "inputs": [encode_input(x, label) for x, label in journal]}

    def replay(self, states: Iterable[dict[str, Any]]) -> None:
        """Continue a fresh adaptation (of the calibrated decoder) through recorded compact
        states, in order; the last one's counters are checked against the result."""
        if self.updates:
            raise ValueError("replay needs the adaptation as calibrated (no updates yet)")
        last: dict[str, Any] | None = None
        for state in states:
            if state.get("mode") != self.mode:
                raise ValueError(f"decoder state is for adaptation {state.get('mode')!r}, "
                                 f"not {self.mode!r}")
            for item in state["inputs"]:
                self.update(*decode_input(item))
            last = state
        self._journal = []
        if last is not None and (last["updates"] != self.updates
                                 or last["error_prior"] != self.error_prior):
            raise ValueError(f"the recorded decoder updates do not replay to the recorded state "
                             f"({self.updates} updates, expected {last['updates']})")

    def _names(self) -> tuple[str, ...]:
        return _RIEMANN_ARRAYS if self._riemann else _STATE_ARRAYS

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("mode") != self.mode:
            raise ValueError(f"decoder state is for adaptation {state.get('mode')!r}, "
                             f"not {self.mode!r}")
        if tuple(state.get("offsets", (0,))) != self.offsets:
            raise ValueError(f"decoder state tracks window offsets {state.get('offsets')}, "
                             f"not {list(self.offsets)}")
        arrays = {k: np.asarray(v, dtype=float) for k, v in state["arrays"].items()}
        for owner, names in ((self.decoder, self._names()), (self, _OWN_ARRAYS)):
            for k in names:
                if k not in arrays or arrays[k].shape != np.shape(getattr(owner, k)):
                    raise ValueError(f"decoder state {k} has shape "
                                     f"{arrays[k].shape if k in arrays else None}, expected "
                                     f"{np.shape(getattr(owner, k))}")
                setattr(owner, k, arrays[k])
        self.chosen = int(state["chosen"])
        self.error_prior = float(state["error_prior"])
        self.updates = int(state["updates"])


def tracked_offsets(model: ErrPModel, mode: str, tracking_s: float) -> tuple[int, ...]:
    """The window offsets (samples after the model's delay) an adaptation in ``mode`` tracks
    up to ``tracking_s`` later, only for modes with labels: steps of two of the paper
    features' time steps (31 ms at 256 Hz; each offset's time features are the previous
    one's moved by two; steps of one tracked no better in offline replays of recorded
    sessions, at twice the cost)."""
    if tracking_s <= 0 or mode not in _LABELLED:
        return (0,)
    step = 2 * int(getattr(model.decoder, "time_step", DEFAULT_TIME_STEP))
    return tuple(range(0, int(tracking_s * model.sampling_rate) + 1, step))


def encode_input(features: np.ndarray, label: bool | None) -> dict[str, Any]:
    """One update's input as JSON: the features' float64 bytes (exact, deflated: the
    offsets' windows overlap, so their time features repeat) and the label."""
    x = np.ascontiguousarray(features, dtype="<f8")
    return {"label": label, "shape": list(x.shape), "deflated": True,
            "x": base64.b64encode(zlib.compress(x.tobytes(), 6)).decode("ascii")}


def decode_input(item: dict[str, Any]) -> tuple[np.ndarray, bool | None]:
    """The input :func:`encode_input` wrote; a ValueError names what does not fit (a size
    other than its shape's, more than a few windows' worth: nothing is inflated beyond it)."""
    shape = [int(n) for n in item["shape"]]
    size = 8 * math.prod(shape)
    if not 0 < size <= _MAX_INPUT_BYTES or min(shape) < 1:
        raise ValueError(f"decoder update input of shape {shape}: not a few windows' features")
    raw = base64.b64decode(item["x"], validate=True)
    if item.get("deflated"):
        inflate = zlib.decompressobj()
        raw = inflate.decompress(raw, size)
        if inflate.unconsumed_tail or not inflate.eof:
            raise ValueError(f"decoder update input: more or less than its shape {shape} holds")
    if len(raw) != size:
        raise ValueError(f"decoder update input: {len(raw)} bytes for shape {shape}")
    x = np.frombuffer(raw, dtype="<f8").reshape(shape)
    return x.copy(), item["label"]
