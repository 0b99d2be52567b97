"""One progress mechanism: a live line on a terminal, plain lines in a log, nothing when quiet."""

from __future__ import annotations

import argparse
import io

from hypothesis import given, settings
from hypothesis import strategies as st

from errloop.cli.progress import Progress


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


@settings(max_examples=60, deadline=None)
@given(steps=st.lists(st.floats(0.0, 30.0), min_size=1, max_size=80))
def test_a_log_gets_plain_periodic_lines_and_the_last_state(steps):
    clock, out = FakeClock(), io.StringIO()
    p = Progress("run", out, live=False, every_s=10.0, clock=clock)
    total = len(steps)
    for done, dt in enumerate(steps, 1):
        clock.t += dt
        p.update(done, total, "training")
    p.close()
    text = out.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert lines and lines[-1].startswith(f"run: training  {total}/{total}")
    assert len(lines) <= 1 + sum(steps) / 10.0 + 1  # at most one line per period, and the end
    assert text.endswith("\n")


def test_a_log_line_is_written_for_the_state_left_pending_at_close():
    clock, out = FakeClock(), io.StringIO()
    p = Progress("study", out, live=False, every_s=10.0, clock=clock)
    p.update(1, 100)
    clock.t = 1.0
    p.update(2, 100)  # too soon for a line
    p.close()
    assert out.getvalue().splitlines()[-1].startswith("study: 2/100")


def test_a_terminal_gets_one_line_rewritten_in_place():
    clock, out = FakeClock(), io.StringIO()
    p = Progress("calibrate", out, live=True, min_interval=0.0, clock=clock)
    for done in range(1, 12):
        clock.t += 1.0
        p.update(done, 11, "delays")
    p.close()
    text = out.getvalue()
    assert text.count("\n") == 1 and text.endswith("\n") and text.count("\r") == 11
    assert "ETA 0 s" in text.split("\r")[-1]


def test_quiet_writes_nothing():
    out = io.StringIO()
    p = Progress.for_args("run", argparse.Namespace(quiet=True), stream=out, live=False)
    p.update(5, 5)
    p.callback("x")(3, 5)
    p.close()
    assert out.getvalue() == ""


def test_not_a_terminal_is_detected_from_the_stream():
    assert Progress("run", io.StringIO()).live is False
