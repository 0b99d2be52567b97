"""The ``lsl://`` driver over the in-memory LSL streams, in virtual time: the same
``LSLAmplifier`` as on loopback, an outlet on an amplifier PC whose clock is off the
session's, a lost and re-published outlet; and the in-memory streams held to liblsl's own
behaviour where the driver depends on it (pylsl on loopback side by side)."""

from __future__ import annotations

import threading
import time
import uuid

import numpy as np
import pytest
from pylsl.util import LostError
from pylsl.util import TimeoutError as LSLTimeoutError

from errloop.core.decoding.montage import PAPER_MONTAGE
from errloop.core.runtime.clock import VirtualClock
from errloop.core.runtime.events import DeviceCondition, EventBus, EventLog
from errloop.devices.amplifiers.lsl_amplifier import LSLAmplifier
from errloop.devices.base import DeviceContext, DeviceError, StreamState
from errloop.devices.lsl.lsl_outlet import EEGOutlet
from errloop.devices.lsl.memory_streams import (
    TIME_PROBE_COUNT,
    TIME_PROBE_INTERVAL_S,
    _MemoryInlet,
    parse_predicate,
)
from errloop.devices.lsl.sample_streams import PylslStreams, SampleStreams
from errloop.devices.transport import MemoryNetwork

pytestmark = pytest.mark.timeout(120)
FS = 256.0
PUSH_S = 0.02
N_CH = len(PAPER_MONTAGE)


NEVER = (1e9, 1e9)


def _samples(start: int, n: int) -> np.ndarray:
    """Samples whose first channel is their index."""
    k = start + np.arange(n, dtype=float)
    return np.column_stack([k] + [np.sin(k / (c + 1)) for c in range(N_CH - 1)])


def _amplifier_pc(clock, streams: SampleStreams, offset: float, down: tuple[float, float],
                  end: float, quiet: tuple[float, float] = (1e9, 1e9)) -> None:
    """Publish sample k at session time k / FS, stamped on the host's clock (session time
    + ``offset``), every 20 ms; no outlet during ``down`` (then a new one, same source);
    the outlet kept but nothing pushed during ``quiet`` (then the backlog at once)."""
    outlet, sent = None, 0
    while clock.now() < end:
        clock.sleep(PUSH_S)
        if quiet[0] <= clock.now() < quiet[1]:
            continue
        if down[0] <= clock.now() < down[1]:
            if outlet is not None:
                outlet.close()
                outlet = None
            sent = int(clock.now() * FS)  # the samples of the outage never go out
            continue
        if outlet is None:
            outlet = EEGOutlet("amp", PAPER_MONTAGE, FS, source_id="amp-sn-1", streams=streams)
        n = int(clock.now() * FS) - sent
        outlet.push(_samples(sent, n), (sent + np.arange(n)) / FS + offset)
        sent += n
    if outlet is not None:
        outlet.close()


def _session(seed: int, offset: float, latency: float, down: tuple[float, float] = (1e9, 1e9),
             until: float = 8.0, quiet: tuple[float, float] = (1e9, 1e9)) -> dict:
    clock = VirtualClock()
    net = MemoryNetwork(clock, latency_s=latency, seed=seed, lsl_host_offset_s=offset)
    bus = EventBus()
    log = EventLog(bus)
    amp = LSLAmplifier(DeviceContext(clock, bus, network=net), stream_name="amp",
                       stall_s=0.5)
    chunks = []
    with clock.participant():
        pc = clock.spawn(lambda: _amplifier_pc(clock, net.lsl, offset, down, until + 1.0,
                                               quiet), "amplifier-pc")
        clock.sleep(0.05)
        amp.open(2.0)
        opened = clock.now()
        while clock.now() < until:
            chunk = amp.read(0.1)
            if len(chunk):
                chunks.append((clock.now(), chunk))
        states = amp.stream_state
        pulling_threads = sum(t.name.endswith("-pull") for t in threading.enumerate())
        amp.close()
        clock.join(pc, 5.0)
    conditions = [(e.t, e.condition, e.detail) for e in log.of_type(DeviceCondition)]
    return {"opened": opened, "chunks": chunks, "state": states, "conditions": conditions,
            "offsets": amp.clock_offsets, "header": amp.source_header_xml,
            "pulling_threads": pulling_threads}


def test_samples_arrive_whole_on_the_session_clock_whatever_the_host_offset():
    """Over random host clock offsets and network latencies: every sample once, in order,
    mapped to its session time by time_correction (which took liblsl's probe round)."""
    rng = np.random.default_rng(5)
    for _ in range(6):
        offset = float(rng.uniform(-5e4, 5e4))
        latency = float(rng.choice([0.0, 3e-4, 2e-3]))
        run = _session(int(rng.integers(1 << 30)), offset, latency, until=3.0)
        # the first offset is measured before the pull starts: after the probe round
        assert run["opened"] >= 0.05 + TIME_PROBE_COUNT * TIME_PROBE_INTERVAL_S
        assert run["offsets"][0].offset == pytest.approx(-offset, abs=1e-9)
        data = np.concatenate([c.data for _, c in run["chunks"]])
        stamps = np.concatenate([c.timestamps for _, c in run["chunks"]])
        index = data[:, 0]
        assert np.array_equal(index, np.arange(index[0], index[0] + len(index)))
        np.testing.assert_allclose(stamps, index / FS, atol=1e-6)
        # a sample is read no earlier than it was taken plus the network's latency
        for read_at, chunk in run["chunks"]:
            assert chunk.timestamps[-1] + latency <= read_at + 1e-9
        assert not any(c.gap_before for _, c in run["chunks"])
        assert [c for _, c, _ in run["conditions"]] == []


def test_a_seed_gives_the_same_stream_and_the_header_is_liblsls():
    a = _session(3, 100.0, 3e-4, down=(4.0, 5.0))
    b = _session(3, 100.0, 3e-4, down=(4.0, 5.0))
    assert [(t, c.timestamps.tolist()) for t, c in a["chunks"]] == [
        (t, c.timestamps.tolist()) for t, c in b["chunks"]]
    assert a["conditions"] == b["conditions"] and a["header"] == b["header"]
    assert "<hostname>memory-lsl</hostname>" in a["header"]
    assert "<label>Fz</label>" in a["header"] and "<uid>" in a["header"]


@pytest.mark.parametrize(("down", "quiet"), [(NEVER, NEVER), (NEVER, (2.0, 2.3)),
                                             (NEVER, (2.0, 3.1)), ((4.0, 5.0), NEVER)],
                         ids=["flowing", "quiet", "stalled", "outlet-lost"])
def test_the_pull_loop_as_clock_callbacks_keeps_the_tasks_timeline(monkeypatch, down, quiet):
    """In memory the driver pulls without a thread while the stream flows (a stall or loss
    hands the loop to a task, which searches): the same reads at the same moments, the
    same conditions and offsets as the pull task's."""
    callbacks = _session(2, 321.0, 3e-4, down=down, quiet=quiet)
    monkeypatch.delattr(_MemoryInlet, "pull_chunk_then")
    task = _session(2, 321.0, 3e-4, down=down, quiet=quiet)
    handed_on = bool(callbacks["conditions"])
    assert handed_on == (quiet[1] - quiet[0] > 0.5 or down != NEVER)
    assert callbacks["pulling_threads"] == int(handed_on)
    assert task["pulling_threads"] == 1
    assert [(t, c.timestamps.tolist(), c.data.tolist()) for t, c in callbacks["chunks"]] == [
        (t, c.timestamps.tolist(), c.data.tolist()) for t, c in task["chunks"]]
    assert callbacks["conditions"] == task["conditions"]
    assert callbacks["offsets"] == task["offsets"]


def test_a_lost_outlet_is_reported_and_the_republished_one_found_with_a_gap():
    run = _session(1, -2500.0, 3e-4, down=(4.0, 5.0))
    kinds = [(round(t, 4), c) for t, c, _ in run["conditions"]]
    assert [c for _, c in kinds] == ["stream_lost", "ok"]
    lost_t, ok_t = kinds[0][0], kinds[1][0]
    assert 4.0 <= lost_t <= 4.0 + PUSH_S + 1e-3  # seen one latency after the outlet went
    # found again within a search period plus the new inlet's probe round
    assert 5.0 < ok_t <= 5.0 + 0.25 + 0.2 + TIME_PROBE_COUNT * TIME_PROBE_INTERVAL_S + 0.01
    assert "reconnected" in run["conditions"][1][2] and run["state"] is StreamState.OK
    chunks = [c for _, c in run["chunks"]]
    gaps = [i for i, c in enumerate(chunks) if c.gap_before]
    assert len(gaps) == 1
    before = np.concatenate([c.data[:, 0] for c in chunks[:gaps[0]]])
    after = np.concatenate([c.data[:, 0] for c in chunks[gaps[0]:]])
    assert before[-1] < 4.0 * FS  # what was still buffered at the loss never came
    assert after[0] >= 5.0 * FS  # the outage's samples were never published
    assert np.array_equal(after, np.arange(after[0], after[0] + len(after)))
    stamps = np.concatenate([c.timestamps for c in chunks])
    np.testing.assert_allclose(stamps, np.concatenate([before, after]) / FS, atol=1e-6)
    assert len(run["offsets"]) >= 2  # measured again on the new stream


def test_a_missing_stream_is_a_timeout_of_exactly_the_open_timeout():
    clock = VirtualClock()
    net = MemoryNetwork(clock)
    with clock.participant():
        amp = LSLAmplifier(DeviceContext(clock, EventBus(), network=net), stream_name="none")
        with pytest.raises(DeviceError, match="no LSL stream matching name='none'"):
            amp.open(1.5)
        assert clock.now() == 1.5


def test_predicates_other_than_the_drivers_are_refused():
    assert parse_predicate("name='a b' and type='EEG'") == {"name": "a b", "type": "EEG"}
    with pytest.raises(ValueError, match="resolve by name="):
        parse_predicate("starts-with(name,'a')")


# ------------------------------------------------------- liblsl's behaviour, side by side


def _memory_streams() -> tuple[VirtualClock, SampleStreams]:
    clock = VirtualClock()
    return clock, MemoryNetwork(clock, latency_s=3e-4).lsl


def _lost_with_samples_buffered(streams: SampleStreams, wait) -> dict:
    """Publish, open an inlet, push 100 samples, let them arrive, destroy the outlet."""
    name = f"errloop-test-{uuid.uuid4().hex[:10]}"
    outlet = EEGOutlet(name, PAPER_MONTAGE, FS, source_id=name, streams=streams)
    [found] = streams.resolve(f"name='{name}'", 5.0)
    inlet = streams.inlet(found, max_buflen=10)
    inlet.open_stream(5.0)
    with pytest.raises(LSLTimeoutError):
        inlet.time_correction(0.0)  # no estimate before the probe round
    offset = inlet.time_correction(5.0)
    wait(0.1)
    outlet.push(_samples(0, 100), np.arange(100) / FS)
    wait(0.3)
    first, _ = inlet.pull_chunk(timeout=0.0, max_samples=10)
    outlet.close()
    del outlet
    wait(0.3)
    out = {"first": len(first), "offset_is_small": abs(offset) < 0.01}
    try:
        data, _ = inlet.pull_chunk(timeout=0.0, max_samples=1000)
        out["after_loss"] = len(data)
    except LostError:
        out["after_loss"] = "LostError"
    try:
        inlet.time_correction(0.0)
        out["time_correction"] = "ok"
    except LostError:
        out["time_correction"] = "LostError"
    out["resolved"] = len(streams.resolve(f"name='{name}'", 0.3))
    return out


def test_a_lost_outlet_looks_to_an_inlet_as_it_does_in_liblsl():
    """The same sequence on liblsl (loopback) and in memory: 10 samples pulled, then the
    outlet destroyed with 90 still buffered — both raise LostError on the next pull
    (the buffered 90 are not handed out), and resolving no longer finds the stream."""
    real = _lost_with_samples_buffered(PylslStreams(), time.sleep)
    clock, streams = _memory_streams()
    with clock.participant():
        memory = _lost_with_samples_buffered(streams, clock.sleep)
    expected = {"first": 10, "offset_is_small": True, "after_loss": "LostError",
                "time_correction": "LostError", "resolved": 0}
    assert real == expected
    assert memory == expected


def test_an_inlet_keeps_max_buflen_seconds_and_min_samples_returns_early():
    clock, streams = _memory_streams()
    with clock.participant():
        outlet = EEGOutlet("buf", PAPER_MONTAGE, FS, streams=streams)
        [found] = streams.resolve("name='buf'", 1.0)
        inlet = streams.inlet(found, max_buflen=1)
        inlet.open_stream(1.0)
        outlet.push(_samples(0, 400), np.arange(400) / FS)
        clock.sleep(0.01)
        data, stamps = inlet.pull_chunk(timeout=0.0, max_samples=1000)
        assert data[:, 0].tolist() == list(range(400 - 256, 400))  # the oldest went
        outlet.push(_samples(400, 3), np.arange(400, 403) / FS)
        t0 = clock.now()
        data, _ = inlet.pull_chunk(timeout=0.5, max_samples=10, min_samples=1)
        assert len(data) == 3 and clock.now() - t0 == pytest.approx(3e-4)
        data, _ = inlet.pull_chunk(timeout=0.5, max_samples=10)  # waits for all 10
        assert len(data) == 0 and clock.now() - t0 == pytest.approx(0.5 + 3e-4)
