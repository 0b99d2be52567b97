"""scikit-learn tags of the project's estimators, so sklearn's own checks know what they take.

EEG estimators take epochs or windows ``(n_trials, n_channels, n_samples)``, not the 2-D
tables sklearn assumes by default; stateless transformers need no ``fit`` (sklearn's
``check_is_fitted`` then passes for them, while fitted estimators raise ``NotFittedError``).
"""

from __future__ import annotations

from sklearn.utils import Tags

__all__ = ["EpochsInput", "Stateless"]


class EpochsInput:
    """Mixin (left of ``BaseEstimator``): ``X`` is 3-D, trials x channels x samples."""

    def __sklearn_tags__(self) -> Tags:
        tags = super().__sklearn_tags__()  # type: ignore[misc]
        tags.input_tags.three_d_array = True
        tags.input_tags.two_d_array = False
        return tags


class Stateless:
    """Mixin (left of ``BaseEstimator``): ``fit`` learns nothing, ``transform`` works unfitted."""

    def __sklearn_tags__(self) -> Tags:
        tags = super().__sklearn_tags__()  # type: ignore[misc]
        tags.requires_fit = False
        return tags
