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
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from errloop.core.decoding.decoders import ErrPDecoder, FeatureDecoder, XdawnTangentDecoder

__all__ = ["ADAPTATIONS", "AdaptationStep", "FeatureAdaptation", "decode_input", "encode_input"]

#: Values of ``[decoding] adaptation``; "none" is the paper (the decoder stays frozen).
ADAPTATIONS = ("none", "supervised", "unsupervised", "both")

_STATE_ARRAYS = ("mean_", "scale_", "coef_", "intercept_")
_RIEMANN_ARRAYS = ("reference_", "coef_", "intercept_")


@dataclass(frozen=True)
class AdaptationStep:
    """One update as recorded: which kind, the label used (None unsupervised), and the
    hinge loss (supervised) or the standardisation's mean shift (unsupervised) it applied."""

    kind: str
    label: bool | None
    size: float


class FeatureAdaptation:
    """Online supervised / unsupervised updates of a fitted paper decoder, in place."""

    def __init__(self, decoder: ErrPDecoder, mode: str, forgetting: float = 0.98,
                 aggressiveness: float = 1.0) -> None:
        if mode not in ADAPTATIONS or mode == "none":
            raise ValueError(f"adaptation {mode!r}: expected one of {', '.join(ADAPTATIONS[1:])}")
        if not isinstance(decoder, FeatureDecoder | XdawnTangentDecoder):
            raise ValueError(f"adaptation is implemented for the paper and xDAWN decoders, "
                             f"not {decoder.name!r}")
        self._riemann = isinstance(decoder, XdawnTangentDecoder)
        if not 0.0 < forgetting < 1.0:
            raise ValueError(f"forgetting factor {forgetting}: expected 0 < λ < 1")
        self.decoder = decoder
        self.mode = mode
        self.forgetting = float(forgetting)
        self.aggressiveness = float(aggressiveness)
        self.var_ = np.zeros(0) if self._riemann else decoder.scale_**2
        self.error_prior = 0.5
        self.updates = 0
        #: inputs of the updates made since the last compact state (see compact_state)
        self._journal: list[dict[str, Any]] = []

    def applies(self, labelled: bool) -> bool:
        """Whether a window with (route learning) or without (target learning) a label is
        used by this mode."""
        if labelled:
            return self.mode in ("supervised", "both")
        return self.mode in ("unsupervised", "both")

    def update(self, features: np.ndarray, label: bool | None) -> AdaptationStep | None:
        """Learn from one decided window's prepared features (label None: unlabelled);
        None when this mode does not use such a window."""
        if not self.applies(label is not None):
            return None
        x = np.asarray(features, dtype=float)
        x = x if self._riemann else x.ravel()
        step = (self._supervised(x, bool(label)) if label is not None
                else self._unsupervised(x))
        self.updates += 1
        self._journal.append(encode_input(x, None if label is None else bool(label)))
        return step

    def _supervised(self, x: np.ndarray, is_error: bool) -> AdaptationStep:
        d, lam = self.decoder, self.forgetting
        self.error_prior = lam * self.error_prior + (1.0 - lam) * float(is_error)
        prior = self.error_prior if is_error else 1.0 - self.error_prior
        y = 1.0 if is_error else -1.0
        z = self._vector(x)
        loss = max(0.0, 1.0 - y * (float(z @ d.coef_) + float(d.intercept_[0])))
        if loss > 0.0:  # the margin on this window moves by tau (|z|^2 + 1): at most C / 2prior
            tau = min(self.aggressiveness * 0.5 / max(prior, 1e-3), loss) / (z @ z + 1.0)
            d.coef_ = d.coef_ + tau * y * z
            d.intercept_ = d.intercept_ + tau * y
        return AdaptationStep("supervised", is_error, loss)

    def _vector(self, x: np.ndarray) -> np.ndarray:
        """What the linear weights act on: standardised features, or the tangent vector."""
        d = self.decoder
        if self._riemann:
            return d.tangent_features(x[None])[0]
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
        arrays = {k: getattr(d, k) for k in self._names()} | {"var_": self.var_}
        return {"mode": self.mode, "error_prior": self.error_prior, "updates": self.updates,
                "arrays": {k: np.asarray(v, dtype=float).tolist() for k, v in arrays.items()}}

    def compact_state(self) -> dict[str, Any]:
        """The counters and the inputs of the updates made since the previous compact state
        (consumed: each update is in exactly one compact state). The calibrated decoder with
        every compact state's inputs replayed in order is this adaptation."""
        journal, self._journal = self._journal, []
        return {"mode": self.mode, "error_prior": self.error_prior, "updates": self.updates,
                "inputs": journal}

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
        arrays = {k: np.asarray(v, dtype=float) for k, v in state["arrays"].items()}
        for k in self._names():
            if arrays[k].shape != np.shape(getattr(self.decoder, k)):
                raise ValueError(f"decoder state {k} has shape {arrays[k].shape}, expected "
                                 f"{np.shape(getattr(self.decoder, k))}")
            setattr(self.decoder, k, arrays[k])
        self.var_ = arrays["var_"]
        self.error_prior = float(state["error_prior"])
        self.updates = int(state["updates"])


def encode_input(features: np.ndarray, label: bool | None) -> dict[str, Any]:
    """One update's input as JSON: the features' float64 bytes (exact) and the label."""
    x = np.ascontiguousarray(features, dtype="<f8")
    return {"label": label, "shape": list(x.shape),
            "x": base64.b64encode(x.tobytes()).decode("ascii")}


def decode_input(item: dict[str, Any]) -> tuple[np.ndarray, bool | None]:
    x = np.frombuffer(base64.b64decode(item["x"]), dtype="<f8").reshape(item["shape"])
    return x.copy(), item["label"]
