"""Eight synthetic subjects modelled on the paper's Tables I/II (spec §3).

Each preset sets the ErrP's latency and difficulty. They are tuned for the closed-loop
session's own pipeline, on the mean over three base seeds (``python -m benchmarks
fidelity``): each condition's mean training AUC near the paper's and each subject's best
delay near its published one (24 sessions: mean training AUC V / VT 0.732 / 0.691, paper
0.73 / 0.69; every subject's mean best delay within ±0.1 s of the paper's, VT 0.30 s and V
0.55 s on average, paper 0.30 / 0.53). A best delay is the argmax of a flat curve: the 0.8 s
window holds most of the ErrP from several delays on, so the AUC per delay has a plateau a
few hundredths high and one seed's argmax scatters over it by ±0.2 s. Where the plateau lies
is what a preset sets. For a hard subject (S04: difficulty 0.75, AUC ~0.6) the plateau is
the faint ErrP barely above chance, and any power left in the late windows competes with it:
the 5-10 Hz increase 1-1.5 s after an error shrinks with the ErrP
(``ResponseModel.theta_gain``), or S04's windows of 0.8-1.8 s, which hold none of its ErrP,
win on some seeds (its best delays were 1.0, 0.5, 0.3 s offline; 0.8, 0.3, 0.8 in the
sessions, paper 0.2). A late latency stretches the plateau to the right (S07 at +0.15 s:
best delays 0.8, 0.6, 0.9 s, paper 0.6; +0.125 s centres it). So one offline run (``python
-m errloop.sims.subjects.calibrate_presets``, seed :data:`CALIBRATION_SEED`) checks the AUCs
and the ordering, not every delay. The latencies stay within ±0.15 s (the ErrP stretches
with them, see ``ResponseModel.latency_s``) so that the eight subjects still average into
the paper's grand average (~270 and ~650 ms).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

from errloop.core.decoding.montage import PAPER_MONTAGE
from errloop.core.decoding.paper_results import PUBLISHED, Published
from errloop.sims.subjects.eeg import BackgroundModel, ResponseModel, SyntheticEEG

__all__ = ["CALIBRATION_SEED", "PRESETS", "SubjectPreset", "preset", "subject_eeg"]

#: The seed of the offline check (training labels and EEG) and of a simulated amplifier
#: outside a session.
CALIBRATION_SEED = 1


@dataclass(frozen=True)
class SubjectPreset:
    name: str
    latency_s: float  # ErrP latency shift of this subject
    difficulty: float  # 0 = full ErrP ... 1 = none
    lapse_rate: float = 0.1

    @property
    def published(self) -> Published:
        """The subject's row of the paper's results table."""
        return PUBLISHED[self.name]

    @property
    def condition(self) -> str:
        """The subject's condition in the paper ("V" or "VT")."""
        return self.published.condition

    def response_model(self) -> ResponseModel:
        return ResponseModel(condition=self.condition, latency_s=self.latency_s,
                             difficulty=self.difficulty, lapse_rate=self.lapse_rate)


PRESETS: dict[str, SubjectPreset] = {
    p.name: p
    for p in (
        SubjectPreset("S01", -0.05, 0.140),
        SubjectPreset("S03", 0.10, 0.790),
        SubjectPreset("S05", 0.00, 0.669),
        SubjectPreset("S07", 0.125, 0.511),
        SubjectPreset("S02", 0.05, 0.529),
        SubjectPreset("S04", -0.15, 0.750),
        SubjectPreset("S06", -0.15, 0.510),
        SubjectPreset("S08", 0.00, 0.663),
    )
}


def preset(name: str) -> SubjectPreset:
    try:
        return PRESETS[name.upper()]
    except KeyError:
        raise ValueError(f"unknown subject preset {name!r}; presets: {sorted(PRESETS)}") from None


def subject_eeg(
    name: str,
    seed: int = CALIBRATION_SEED,
    channel_names: Sequence[str] = PAPER_MONTAGE,
    sampling_rate: float = 256.0,
    background: BackgroundModel | None = None,
    **response_changes: object,
) -> SyntheticEEG:
    """A generator for preset ``name`` (optionally with some response parameters changed)."""
    model = preset(name).response_model()
    if response_changes:
        model = dataclasses.replace(model, **response_changes)
    return SyntheticEEG(channel_names, sampling_rate, seed, background, model,
                        subject=preset(name).name)
