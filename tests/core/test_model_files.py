"""Model files that lie: invalid numbers and shapes, bombs, truncations, random corruption.

Each either loads to the very model that was saved or is refused with ModelFileError."""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import pytest
from errp_synth import FS, MONTAGE, make_stream
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from errloop.core.decoding.calibration import calibrate
from errloop.core.decoding.epochs import extract_epochs
from errloop.core.decoding.model_io import ModelFileError, load_model, save_model
from errloop.core.decoding.preprocessing import preprocess_offline


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    data, stamps, onsets, labels = make_stream(120, amplitude=1.5, seed=5)
    epochs = extract_epochs(preprocess_offline(data, FS), stamps, onsets, FS, labels=labels)
    out = {}
    folder = tmp_path_factory.mktemp("models")
    for name in ("paper", "xdawn"):
        model = calibrate(epochs.epochs, epochs.labels, FS, delays=(0.4,), decoder=name,
                          channel_names=MONTAGE).model
        out[name] = (save_model(model, folder / f"{name}.npz"), model, epochs.epochs[:20])
    return out


def rewrite(src, dst, change):
    """Copy the archive ``src`` to ``dst`` with ``change(arrays, meta)`` applied."""
    with np.load(src, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    meta = json.loads(str(arrays.pop("meta")))
    change(arrays, meta)
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez(dst, **arrays)
    return dst


def set_array(name, value):
    def change(arrays, _meta):
        arrays[name] = value(arrays[name]) if callable(value) else value
    return change


def set_meta(key, value):
    def change(_arrays, meta):
        meta[key] = value
    return change


def with_nan(a):
    a = a.astype(float).copy()
    a.flat[0] = np.nan
    return a


def with_inf(a):
    a = a.astype(float).copy()
    a.flat[-1] = np.inf
    return a


CORRUPTIONS = {
    "paper": [
        ("nan coef", set_array("decoder.coef_", with_nan), "not finite"),
        ("inf mean", set_array("decoder.mean_", with_inf), "not finite"),
        ("zero scale", set_array("decoder.scale_", np.zeros_like), "scale_"),
        ("short coef", set_array("decoder.coef_", lambda a: a[:-3]), "shape"),
        ("2-D coef", set_array("decoder.coef_", lambda a: a[None, :]), "shape"),
        ("two intercepts", set_array("decoder.intercept_", np.zeros(2)), "shape"),
        ("string array", set_array("decoder.coef_", np.array(["a", "b"])), "numbers"),
        ("extra entry", set_array("evil", np.zeros(3)), "unexpected entry"),
        ("nan rate", set_meta("sampling_rate", float("nan")), "sampling rate"),
        ("zero rate", set_meta("sampling_rate", 0.0), "sampling rate"),
        ("negative window", set_meta("window_s", -1.0), "window"),
        ("nan delay", set_meta("delay", float("nan")), "delay"),
        ("no channels", set_meta("channel_names", []), "channel"),
        ("numbered channels", set_meta("channel_names", [1, 2]), "channel"),
        ("wrong montage size", set_meta("channel_names", MONTAGE[:-2]), "shape"),
        ("odd settings", set_meta("decoder_settings", {"time_step": "x"}), "settings"),
    ],
    "xdawn": [
        ("nan filters", set_array("decoder.filters_", with_nan), "not finite"),
        ("wrong filters", set_array("decoder.filters_", lambda a: a[:, :-1]), "shape"),
        ("wrong prototypes", set_array("decoder.prototypes_", lambda a: a[:, :-5]), "shape"),
        ("inf reference", set_array("decoder.reference_", with_inf), "not finite"),
        ("asymmetric reference", set_array("decoder.reference_",
                                           lambda a: a + np.triu(np.ones_like(a), 1)),
         "reference_"),
    ],
}


@pytest.mark.parametrize("decoder", ["paper", "xdawn"])
def test_invalid_models_are_refused_with_the_reason(saved, tmp_path, decoder):
    path, _model, _epochs = saved[decoder]
    for label, change, reason in CORRUPTIONS[decoder]:
        bad = rewrite(path, tmp_path / f"{label}.npz", change)
        with pytest.raises(ModelFileError, match=reason):
            load_model(bad)


def test_a_zip_bomb_is_refused_without_expanding_it(tmp_path, saved):
    path, *_ = saved["paper"]
    block = bytes(1 << 20)
    # 2 GiB of zeros, about 2 MB compressed, under a name a model has
    bomb2 = tmp_path / "bomb2.npz"
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(bomb2, "w", zipfile.ZIP_DEFLATED) as zf:
        for info in src.infolist():
            if info.filename != "decoder.coef_.npy":
                zf.writestr(info.filename, src.read(info))
        with zf.open("decoder.coef_.npy", "w", force_zip64=True) as fh:
            for _ in range(2048):
                fh.write(block)
    assert bomb2.stat().st_size < 4 << 20
    with pytest.raises(ModelFileError, match="too large"):  # from the directory: not expanded
        load_model(bomb2)


def test_a_lying_array_header_is_refused_without_allocating(tmp_path, saved):
    path, *_ = saved["paper"]
    liar = tmp_path / "liar.npz"
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False,
                                                  "shape": (1 << 40,)})
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(liar, "w") as zf:
        for info in src.infolist():
            data = src.read(info)
            if info.filename == "decoder.coef_.npy":
                data = b"\x93NUMPY\x01\x00" + header.getvalue()[8:] + bytes(64)
            zf.writestr(info.filename, data)
    with pytest.raises(ModelFileError, match="claims"):
        load_model(liar)


def test_deep_json_and_truncations_never_escape(tmp_path, saved):
    path, *_ = saved["paper"]
    deep = rewrite(path, tmp_path / "deep.npz", set_meta("cv", json.loads(
        '{"a": ' * 50 + "1" + "}" * 50)))
    load_model(deep)  # nested but fine
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    arrays["meta"] = np.array("[" * 100_000 + "]" * 100_000)
    np.savez(tmp_path / "recursion.npz", **arrays)
    with pytest.raises(ModelFileError):
        load_model(tmp_path / "recursion.npz")
    raw = path.read_bytes()
    for cut in range(0, len(raw), max(1, len(raw) // 60)):
        (tmp_path / "cut.npz").write_bytes(raw[:cut])
        with pytest.raises(ModelFileError):
            load_model(tmp_path / "cut.npz")


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_random_corruptions_load_identically_or_are_refused(saved, tmp_path, data):
    decoder = data.draw(st.sampled_from(["paper", "xdawn"]))
    path, model, epochs = saved[decoder]
    raw = bytearray(path.read_bytes())
    for _ in range(data.draw(st.integers(1, 6))):
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] = data.draw(st.integers(0, 255))
    (tmp_path / "corrupt.npz").write_bytes(bytes(raw))
    try:
        loaded = load_model(tmp_path / "corrupt.npz")
    except ModelFileError:
        return
    assert loaded.decoder_name == model.decoder_name
    assert loaded.channel_names == model.channel_names
    assert (loaded.delay, loaded.window_s, loaded.sampling_rate) == (
        model.delay, model.window_s, model.sampling_rate)
    np.testing.assert_array_equal(loaded.score_epochs(epochs), model.score_epochs(epochs))
