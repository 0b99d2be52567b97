"""Generate docs/protocol.md from the transition tables: ``python -m errloop.protocol.docs``."""

from __future__ import annotations

import sys
from pathlib import Path

from errloop.protocol.calibration_phase import CALIBRATION_TRANSITIONS
from errloop.protocol.machine import Transition
from errloop.protocol.testing import TESTING_TRANSITIONS
from errloop.protocol.training import TRAINING_TRANSITIONS

__all__ = ["render"]


CONTROL = """Every phase calls `SessionControl.checkpoint()` before each command, so pause, resume
and abort work in any state: *pause* holds the protocol before the next command; *resume*
continues from the same state; *abort* ends the session (the recording is left open, so
`errloop run --resume` can continue it; a testing step whose decision had not come yet is
left undone and made again by the resumed run).
A `DeviceCondition` other than `ok` (stream lost, link lost, cuffs gone, protective stop)
stops the robot and the cuffs and pauses (`[faults] policy = "pause"`) or aborts
(`"abort"`); lost cuffs may continue visual-only (`cuffs_lost = "visual_only"`). When every
faulted device reports `ok` the session resumes by itself (`recovery = "auto"`) or waits for
the operator; a fault longer than `max_pause_s` aborts. A move cut short by a pause is
re-issued after the resume. On the wall clock a fault pauses at once and is handled (devices
stopped, resume) on the session's own `faults` task, never on the reporting driver's I/O
thread, which the robot's stop may need.

### A step without a decision

A testing step whose EEG window overlaps a stream gap, or whose EEG does not arrive within
2 s of the window's end, gets no decision (`ErrPWindowLost`, `window_missing`). The learner
update is then told "no decision" explicitly (`errp = None`), not "no ErrP": the step carries
no evidence, so r (route learning) and rt (target learning) are left as they are; the updates
that do not depend on the EEG still run (Q and Qt by Eq. 2 at every step, the +100 at the
target), and the position advances. Such steps are counted: `windows_lost` in
`summary.json`, `lost` in the report's testing performance (`test_lost` in its table). The
simulated amplifier loses windows on purpose with `sim://?dropout=PERIOD_S:LENGTH_S` (the
last `LENGTH_S` s of every `PERIOD_S` s never arrive, as on a lossy wireless link)."""


def _mermaid(transitions: tuple[Transition, ...]) -> str:
    lines = ["```mermaid", "stateDiagram-v2"]
    lines += [f"    {t.source} --> {t.target}: {t.trigger}" for t in transitions]
    return "\n".join([*lines, "```"])


def _table(transitions: tuple[Transition, ...]) -> str:
    rows = ["| state | trigger | next state | note |", "|---|---|---|---|"]
    rows += [f"| {t.source} | {t.trigger} | {t.target} | {t.note} |" for t in transitions]
    return "\n".join(rows)


def render() -> str:
    parts = ["# Protocol state machines", "",
             "Generated from the transition tables in `protocol/` by "
             "`python -m errloop.protocol.docs`; do not edit by hand.", ""]
    for title, table in (("Training", TRAINING_TRANSITIONS),
                         ("Calibration", CALIBRATION_TRANSITIONS),
                         ("Testing (route learning, then target learning)", TESTING_TRANSITIONS)):
        parts += [f"## {title}", "", _table(table), "", _mermaid(table), ""]
    parts += ["## Pause, resume, abort and device faults", "", CONTROL, ""]
    return "\n".join(parts)


if __name__ == "__main__":
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else Path("docs/protocol.md")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(render(), encoding="utf-8")
    print(out)
