"""Save and load :class:`~errloop.core.decoding.model.ErrPModel` files without pickle.

A model file is one ``.npz``: the decoder's fitted arrays under ``decoder.<name>`` and a
JSON document under ``meta`` (format version, decoder name and settings, delay, window,
sampling rate, channel names, CV scores). Loading uses ``allow_pickle=False`` and only
builds decoders the project knows, so opening a model file never executes code from it.
Files are written to a temporary name and renamed, so a crash never leaves half a model.
"""

from __future__ import annotations

import json
import math
import os
import struct
import tempfile
import tokenize
import zipfile
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from errloop.core.decoding.decoders import DECODERS, decoder_settings, make_decoder
from errloop.core.decoding.model import ErrPModel
from errloop.core.runtime.errors import ModelFileError

__all__ = ["MODEL_FORMAT", "ModelFileError", "load_model", "save_model"]

MODEL_FORMAT = "errloop-errp-model/1"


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


#: Size bounds checked on the archive's directory before anything is read or expanded.
MAX_ENTRY_BYTES = 64 << 20
MAX_META_BYTES = 1 << 20
MAX_TOTAL_BYTES = 256 << 20
_NUMERIC_KINDS = "biuf"
#: What can go wrong reading a hostile file; each becomes a ModelFileError.
_READ_ERRORS = (OSError, ValueError, EOFError, MemoryError, RecursionError, OverflowError,
                zipfile.BadZipFile, zlib.error, NotImplementedError, struct.error, KeyError,
                TypeError, IndexError, SyntaxError, tokenize.TokenError)  # last two: npy header


def load_model(
    path: str | os.PathLike[str],
    channel_names: Sequence[str] | None = None,
    sampling_rate: float | None = None,
) -> ErrPModel:
    """Read a model file; with ``channel_names``/``sampling_rate`` also check it fits the stream.

    The archive's entries are checked against the names a model has and bounded in size
    before any is read; every array is checked to be finite and of the shape its decoder
    needs for the model's montage and window (:meth:`ErrPModel.validate`). Raises
    :class:`ModelFileError` for a file that is not a valid model and
    :class:`~errloop.core.decoding.model.MontageMismatchError` naming what differs from the stream.
    """
    path = Path(path)
    try:
        model = _load(path)
    except FileNotFoundError:
        raise ModelFileError(f"{path}: no such model file") from None
    except ModelFileError:
        raise
    except _READ_ERRORS as exc:
        raise ModelFileError(f"{path}: not an errloop model file ({type(exc).__name__}: "
                             f"{_short(exc)})") from None
    if channel_names is not None or sampling_rate is not None:
        model.check_stream(
            channel_names if channel_names is not None else model.channel_names,
            sampling_rate if sampling_rate is not None else model.sampling_rate,
        )
    return model


def _short(exc: BaseException) -> str:
    text = str(exc) or "no detail"
    return text if len(text) <= 200 else text[:200] + "..."


def _load(path: Path) -> ErrPModel:
    with zipfile.ZipFile(path) as archive:
        entries = _checked_entries(path, archive)
        meta = _meta(path, _read_array(path, archive, entries["meta"]))
        name = meta.get("decoder")
        if name not in DECODERS:
            raise ModelFileError(f"{path}: unknown decoder {name!r}")
        expected = {f"decoder.{k}" for k in make_decoder(name, 1.0)._array_names}
        unexpected = sorted(set(entries) - expected - {"meta"})
        if unexpected:
            raise ModelFileError(f"{path}: unexpected entry {unexpected[0]!r} for a {name} "
                                 "model")
        arrays = {key.removeprefix("decoder."): _read_array(path, archive, info)
                  for key, info in entries.items() if key != "meta"}
    try:
        return ErrPModel.from_parts(name, meta, arrays)
    except ValueError as exc:
        raise ModelFileError(f"{path}: invalid model: {exc}") from None


def _checked_entries(path: Path, archive: zipfile.ZipFile) -> dict[str, zipfile.ZipInfo]:
    """The archive's entries by array name, each known and bounded (nothing read yet)."""
    known = {"meta"} | {f"decoder.{k}" for d in DECODERS
                        for k in make_decoder(d, 1.0)._array_names}
    if "meta.npy" not in archive.namelist():
        raise ModelFileError(f"{path}: not an errloop model file (no meta record)")
    entries: dict[str, zipfile.ZipInfo] = {}
    total = 0
    for info in archive.infolist():
        key = info.filename.removesuffix(".npy")
        if key not in known or not info.filename.endswith(".npy"):
            raise ModelFileError(f"{path}: unexpected entry {info.filename!r}")
        if key in entries:
            raise ModelFileError(f"{path}: entry {info.filename!r} appears twice")
        limit = MAX_META_BYTES if key == "meta" else MAX_ENTRY_BYTES
        if info.file_size > limit:
            raise ModelFileError(f"{path}: entry {info.filename!r} is too large "
                                 f"({info.file_size} bytes, at most {limit})")
        total += info.file_size
        entries[key] = info
    if total > MAX_TOTAL_BYTES:
        raise ModelFileError(f"{path}: too large ({total} bytes expanded)")
    return entries


def _read_array(path: Path, archive: zipfile.ZipFile, info: zipfile.ZipInfo) -> np.ndarray:
    """One ``.npy`` entry, its header checked against the entry's size before reading."""
    with archive.open(info) as fh:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
        else:
            raise ModelFileError(f"{path}: {info.filename}: unsupported .npy version {version}")
        if dtype.hasobject or dtype.kind not in _NUMERIC_KINDS + "U":
            raise ModelFileError(f"{path}: {info.filename}: arrays of {dtype} are not allowed")
        count = math.prod(int(n) for n in shape)
        size = count * dtype.itemsize
        if size > info.file_size:
            raise ModelFileError(f"{path}: {info.filename}: header claims {size} bytes, the "
                                 f"entry holds {info.file_size}")
        data = fh.read(size)
    if len(data) != size:
        raise ModelFileError(f"{path}: {info.filename}: truncated")
    return np.frombuffer(data, dtype=dtype).reshape(shape, order="F" if fortran else "C").copy()


def _meta(path: Path, record: np.ndarray) -> dict[str, Any]:
    if record.dtype.kind != "U" or record.shape != ():
        raise ModelFileError(f"{path}: corrupt meta record (not a JSON string)")
    try:
        meta = json.loads(str(record))
    except json.JSONDecodeError as exc:
        raise ModelFileError(f"{path}: corrupt meta record ({exc})") from None
    if not isinstance(meta, dict):
        raise ModelFileError(f"{path}: corrupt meta record (not a JSON object)")
    if meta.get("format") != MODEL_FORMAT:
        raise ModelFileError(
            f"{path}: model format {meta.get('format')!r}, this errloop reads {MODEL_FORMAT!r}"
        )
    return meta
