import numpy as np
import pytest

from errloop.core.decoding.buffer import SampleRingBuffer


def test_ring_buffer_keeps_newest_in_order():
    buf = SampleRingBuffer(capacity=10, n_channels=2)
    written = 0
    rng = np.random.default_rng(0)
    for _ in range(20):
        n = int(rng.integers(0, 7))
        data = np.arange(written, written + n, dtype=float)[:, None].repeat(2, axis=1)
        buf.append(data, np.arange(written, written + n) / 256.0)
        written += n
        d, t = buf.latest(100)
        assert len(d) == min(written, 10)
        assert np.array_equal(d[:, 0], np.arange(written - len(d), written))
        assert np.allclose(t * 256, d[:, 0])
    assert buf.total_written == written
    d, t = buf.since((written - 3) / 256.0)
    assert list(d[:, 0]) == [written - 3, written - 2, written - 1]
    assert buf.last_timestamp() == pytest.approx((written - 1) / 256)


def test_ring_buffer_rejects_bad_shapes_and_handles_oversized_chunks():
    buf = SampleRingBuffer(capacity=4, n_channels=3)
    with pytest.raises(ValueError, match=r"expected \(n, 3\)"):
        buf.append(np.zeros((2, 2)), np.zeros(2))
    with pytest.raises(ValueError, match="timestamps"):
        buf.append(np.zeros((2, 3)), np.zeros(3))
    buf.append(np.arange(30.0).reshape(10, 3), np.arange(10.0))
    d, t = buf.latest(4)
    assert list(t) == [6, 7, 8, 9] and buf.total_written == 10
