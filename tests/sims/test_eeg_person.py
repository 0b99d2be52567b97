"""Simulated amplifier on the session clock and the simulated person watching the task."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from errloop.core.runtime.clock import VirtualClock
from errloop.core.runtime.events import (
    CursorShown,
    EventBus,
    EventLog,
    MoveCommanded,
    StimulusPerceived,
    VibrationStarted,
)
from errloop.devices.base import DeviceContext
from errloop.devices.registry import create_device
from errloop.devices.settings import DeviceSettings
from errloop.devices.url import DeviceURLError
from errloop.sims.devices.amplifier import SimAmplifier
from errloop.sims.subjects.person import PersonModel, SimulatedPerson


def _amp(url: str = "sim://?subject=S02&seed=4", person: PersonModel | None = None,
         config=None):
    """A sim:// amplifier watched by ``person`` (None: by nobody; the test adds its own), in
    the session of ``config`` (None: outside a session)."""
    clock, bus = VirtualClock(), EventBus()
    settings = DeviceSettings.from_config(config) if config is not None else DeviceSettings()
    amp = create_device("amplifier", url, DeviceContext(clock, bus, settings))
    assert isinstance(amp, SimAmplifier) and amp.person_model == PersonModel()
    amp.person_model = person
    return clock, bus, amp


def _read_all(clock, amp, seconds: float, period: float) -> np.ndarray:
    out = []
    with clock.participant():
        amp.open()
        while clock.now() < seconds:
            clock.sleep(period)
            out.append(amp.read(0.0))
    data = np.concatenate([c.data for c in out])
    stamps = np.concatenate([c.timestamps for c in out])
    assert np.allclose(np.diff(stamps), 1 / amp.sampling_rate)
    return data


def test_sim_amplifier_is_deterministic_whatever_the_read_period():
    a = _read_all(*_amp()[::2], seconds=20, period=0.1)
    b = _read_all(*_amp()[::2], seconds=20, period=1.3)
    n = min(len(a), len(b))
    assert n > 19 * 256 and np.array_equal(a[:n], b[:n])


def test_sim_amplifier_url_options_and_errors():
    _, _, amp = _amp("sim://?subject=s05&rate=512&difficulty=0.2&condition=VT&lapse=0.3"
                     "&channels=Fz,FCz,Cz")
    assert amp.channel_names == ("Fz", "FCz", "Cz") and amp.sampling_rate == 512
    r = amp.generator.response
    assert (r.difficulty, r.condition, r.lapse_rate) == (0.2, "VT", 0.3)
    for url, message in [("sim://?subject=S10", "presets are"),
                         ("sim://?difficulty=2", "expected 0-1"),
                         ("sim://?channels=Fz,Q7", "not a 10-10 name"),
                         ("sim://?condition=X", "expected V or VT"),
                         ("sim://?colour=red", "unknown parameter")]:
        with pytest.raises(DeviceURLError, match=message):
            _amp(url)


def _move(trial: int, t: float, frm, to, target=(3, 0)) -> MoveCommanded:
    return MoveCommanded(t=t, phase="training", trial=trial, from_cell=frm, to_cell=to,
                         direction="right", target=target, is_error=False)


def test_person_judges_against_their_target_and_locks_to_the_first_stimulus():
    clock, bus, amp = _amp()
    log = EventLog(bus)
    with clock.participant():
        amp.open()
        person = SimulatedPerson(bus, amp, PersonModel(lapse_start=0.0, lapse_end=None))
        # MoveCommanded.is_error is ignored: the person judges against their own target.
        bus.publish(_move(1, 1.0, (0, 0), (-1, 0)))
        bus.publish(VibrationStarted(t=1.002, trial=1, sites=("left_wrist",), duration=1.0,
                                     sent_t=1.0))
        bus.publish(CursorShown(t=1.010, trial=1, cell=(-1, 0)))  # later: already perceived
        bus.publish(_move(2, 3.5, (-1, 0), (0, 0)))
        bus.publish(CursorShown(t=3.5, trial=2, cell=(0, 0)))
        bus.publish(CursorShown(t=6.0, trial=0, cell=(0, 0)))  # not a trial: no response
        person.close()
    perceived = log.of_type(StimulusPerceived)
    assert [(p.trial, p.t, p.is_error, p.judged_error) for p in perceived] == [
        (1, 1.002, True, True), (2, 3.5, False, False)]
    infos = amp.generator.responses
    assert [i.onset for i in infos] == pytest.approx([1.002 * 256, 3.5 * 256])
    assert [i.is_error for i in infos] == [True, False]


def _session(model: PersonModel, n: int = 1500, interval: float = 2.0, phase="training",
             url: str = "sim://?subject=S02&seed=4", config=None):
    clock, bus, amp = _amp(url, person=model, config=config)
    log = EventLog(bus, StimulusPerceived)
    rng = np.random.default_rng(1)
    with clock.participant():
        amp.open()
        for k in range(1, n + 1):
            t = k * interval
            error = bool(rng.random() < 0.5)
            move = _move(k, t, (0, 0), (-1, 0) if error else (1, 0))
            bus.publish(dataclasses.replace(move, phase=phase))
            bus.publish(CursorShown(t=t, trial=k, cell=(0, 0)))
        amp.close()
    return log.of_type(StimulusPerceived)


@pytest.mark.parametrize("accuracy", [1.0, 0.8, 0.6])
def test_fixed_detection_accuracy(accuracy):
    perceived = _session(PersonModel(accuracy=accuracy))
    correct = np.mean([p.judged_error == p.is_error for p in perceived])
    assert correct == pytest.approx(accuracy, abs=0.03)
    assert all(p.attended for p in perceived)  # no lapses on top of a fixed accuracy


def test_attention_lapses_drift_after_training():
    model = PersonModel(lapse_start=0.1, lapse_end=0.6, drift_s=3000.0)
    perceived = _session(model, phase="route_learning")
    errors = [p for p in perceived if p.is_error]
    early = np.mean([not p.attended for p in errors if p.t < 800])
    late = np.mean([not p.attended for p in errors if p.t > 2200])
    assert early == pytest.approx(0.15, abs=0.07) and late == pytest.approx(0.55, abs=0.07)
    assert all(p.attended for p in perceived if not p.is_error)
    steady = [p for p in _session(model) if p.is_error]  # training: the preset's rate
    assert np.mean([not p.attended for p in steady if p.t > 2200]) == pytest.approx(0.1, abs=0.05)


def test_the_person_comes_with_the_amplifier_and_replayed_stimuli_stay_with_it():
    clock, bus, amp = _amp(person=PersonModel())
    perceived = EventLog(bus, StimulusPerceived)
    with clock.participant():
        amp.open()
        # a resume replays the recorded history: the person re-lives it, the session hears
        # nothing of it (it is on record already)
        history = [_move(1, 1.0, (0, 0), (-1, 0)), CursorShown(t=1.0, trial=1, cell=(-1, 0)),
                   StimulusPerceived(t=1.0, trial=1, is_error=True, judged_error=True,
                                     attended=True)]
        assert amp.replay(history) == 2  # the stimuli only
        assert perceived.events == [] and len(amp.generator.responses) == 1
        clock.sleep_until(3.0)
        bus.publish(_move(2, 3.0, (-1, 0), (0, 0)))
        bus.publish(CursorShown(t=3.0, trial=2, cell=(0, 0)))
        assert [p.trial for p in perceived.of_type(StimulusPerceived)] == [2]
        amp.close()
    bus.publish(_move(3, 5.0, (0, 0), (1, 0)))  # a closed amplifier's person watches no more
    bus.publish(CursorShown(t=5.0, trial=3, cell=(1, 0)))
    assert len(perceived.events) == 1 and len(amp.generator.responses) == 2



def test_the_eeg_and_the_persons_lapses_follow_the_session_seed():
    from errloop.core.runtime.config import SessionConfig, parse_config
    from errloop.sims.subjects.presets import CALIBRATION_SEED

    def config(seed: int) -> SessionConfig:
        return parse_config(f"[session]\nsubject = 'S03'\nseed = {seed}\n")

    assert _amp("sim://", config=config(17))[2].generator.seed == 17
    assert _amp("sim://?seed=5", config=config(17))[2].generator.seed == 5  # the URL's wins
    assert _amp("sim://")[2].generator.seed == CALIBRATION_SEED  # outside a session
    model = PersonModel(lapse_start=0.5, lapse_end=None)

    def lapses(seed: int) -> list[bool]:
        # the same EEG seed in the URL: only the session seed differs
        return [p.attended for p in _session(model, n=200, url="sim://?seed=4",
                                                     config=config(seed))]

    assert lapses(3) == lapses(3) and lapses(3) != lapses(4)
    fixed = dataclasses.replace(model, seed=9)
    assert ([p.attended for p in _session(fixed, n=200, url="sim://", config=config(3))]
            == [p.attended for p in _session(fixed, n=200, url="sim://", config=config(4))])



def test_person_options_are_checked():
    with pytest.raises(ValueError, match="accuracy"):
        PersonModel(accuracy=1.5)


def test_sim_amplifier_in_real_time():
    from errloop.core.runtime.clock import WallClock
    from errloop.sims.subjects.presets import subject_eeg

    clock = WallClock()
    amp = SimAmplifier(DeviceContext(clock, EventBus()), subject_eeg("S01"))
    amp.open()
    total = len(amp.read(1.0))
    clock.sleep(0.3)
    chunk = amp.read(1.0)
    now = clock.now()
    total += len(chunk)
    assert chunk.timestamps[-1] <= now < chunk.timestamps[-1] + 0.1
    assert abs(total - ((chunk.timestamps[-1] - amp.t0) * 256 + 1)) < 1e-6
    assert 0.3 * 256 <= total <= 0.6 * 256
    amp.close()
