"""Save and load :class:`~errloop.core.model.ErrPModel` files without pickle.

A model file is one ``.npz``: the decoder's fitted arrays under ``decoder.<name>`` and a
JSON document under ``meta`` (format version, decoder name and settings, delay, window,
sampling rate, channel names, CV scores). Loading uses ``allow_pickle=False`` and only
builds decoders the project knows, so opening a model file never executes code from it.
Files are written to a temporary name and renamed, so a crash never leaves half a model.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from errloop.core.decoding import DECODERS, decoder_settings, make_decoder
from errloop.core.model import ErrPModel

__all__ = ["MODEL_FORMAT", "ModelFileError", "load_model", "save_model"]

MODEL_FORMAT = "errloop-errp-model/1"


class ModelFileError(ValueError):
    """The file is not a readable errloop ErrP model; the message says why."""


def save_model(model: ErrPModel, path: str | os.PathLike[str]) -> Path:
    """Write ``model`` to ``path`` (conventionally ``*.npz``) atomically; returns the path."""
    path = Path(path)
    meta: dict[str, Any] = {
        "format": MODEL_FORMAT,
        "decoder": model.decoder_name,
        "decoder_settings": decoder_settings(model.decoder),
        "delay": model.delay,
        "window_s": model.window_s,
        "sampling_rate": model.sampling_rate,
        "channel_names": list(model.channel_names),
        "cv": model.cv,
    }
    arrays = {f"decoder.{k}": v for k, v in model.decoder.get_arrays().items()}
    arrays["meta"] = np.array(json.dumps(meta))
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_model(
    path: str | os.PathLike[str],
    channel_names: Sequence[str] | None = None,
    sampling_rate: float | None = None,
) -> ErrPModel:
    """Read a model file; with ``channel_names``/``sampling_rate`` also check it fits the stream.

    Raises :class:`ModelFileError` for a file that is not a model and
    :class:`~errloop.core.model.MontageMismatchError` naming what differs from the stream.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            contents = {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise ModelFileError(f"{path}: no such model file") from None
    except (OSError, ValueError) as exc:
        raise ModelFileError(f"{path}: not an errloop model file ({exc})") from None
    if "meta" not in contents:
        raise ModelFileError(f"{path}: not an errloop model file (no meta record)")
    try:
        meta = json.loads(str(contents["meta"]))
    except json.JSONDecodeError as exc:
        raise ModelFileError(f"{path}: corrupt meta record ({exc})") from None
    if meta.get("format") != MODEL_FORMAT:
        raise ModelFileError(
            f"{path}: model format {meta.get('format')!r}, this errloop reads {MODEL_FORMAT!r}"
        )
    name = meta.get("decoder")
    if name not in DECODERS:
        raise ModelFileError(f"{path}: unknown decoder {name!r}")
    try:
        decoder = make_decoder(name, float(meta["sampling_rate"]), **meta["decoder_settings"])
        decoder.set_arrays(
            {k.removeprefix("decoder."): v for k, v in contents.items() if k != "meta"}
        )
        model = ErrPModel(
            decoder_name=name,
            decoder=decoder,
            delay=float(meta["delay"]),
            window_s=float(meta["window_s"]),
            sampling_rate=float(meta["sampling_rate"]),
            channel_names=tuple(str(c) for c in meta["channel_names"]),
            cv=dict(meta.get("cv", {})),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ModelFileError(f"{path}: incomplete model ({exc})") from None
    if channel_names is not None or sampling_rate is not None:
        model.check_stream(
            channel_names if channel_names is not None else model.channel_names,
            sampling_rate if sampling_rate is not None else model.sampling_rate,
        )
    return model
