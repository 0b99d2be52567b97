"""``--faults SPEC``: every well-formed item is scheduled as written; a bad one is refused
with an error quoting it."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from errloop.sims.rehearsal.fault_spec import (
    FAULT_KINDS,
    FaultSpecError,
    ScheduledFault,
    parse_faults,
)


def test_the_issue_example_parses_into_its_four_faults():
    faults = parse_faults("robot-stall@120s:0.8s,lsl-restart@300s,cuffs-unplug@400s:2s,"
                          "udp-loss:20%")
    assert faults == [ScheduledFault("udp-loss", 0.0, float("inf"), 0.2),
                      ScheduledFault("robot-stall", 120.0, 0.8),
                      ScheduledFault("lsl-restart", 300.0, FAULT_KINDS["lsl-restart"][1]),
                      ScheduledFault("cuffs-unplug", 400.0, 2.0)]


units = st.sampled_from([("s", 1.0), ("", 1.0), ("ms", 1e-3), ("min", 60.0)])


@given(st.lists(st.tuples(st.sampled_from(sorted(FAULT_KINDS)),
                          st.integers(0, 10_000), units, st.integers(1, 5000), units),
                min_size=1, max_size=6))
def test_timed_items_are_scheduled_in_order_at_their_times(items):
    spec = ",".join(f"{kind}@{at}{u1}:{length}{u2}" for kind, at, (u1, _), length, (u2, _)
                    in items)
    faults = parse_faults(spec)
    expected = sorted(((kind, at * f1, length * f2) for kind, at, (_, f1), length, (_, f2)
                       in items), key=lambda x: x[1])
    assert [f.at_s for f in faults] == pytest.approx([e[1] for e in expected])
    got = sorted((f.kind, f.at_s, f.length_s) for f in faults)
    for (kind, at, length), (kind_e, at_e, length_e) in zip(got, sorted(expected), strict=True):
        assert kind == kind_e and at == pytest.approx(at_e) and length == pytest.approx(length_e)


@pytest.mark.parametrize(("spec", "quoted", "says"), [
    ("robot-stal@1s", "robot-stal@1s", "unknown fault 'robot-stal'"),
    ("robot-stall", "robot-stall", "expected robot-stall@TIME"),
    ("robot-stall@soon", "robot-stall@soon", "the time 'soon' is not a time"),
    ("lsl-restart@10s:-1s", "lsl-restart@10s:-1s", "the length '-1s' is not a time"),
    ("cuffs-unplug@10s:0s", "cuffs-unplug@10s:0s", "the length must be > 0"),
    ("udp-loss:120%", "udp-loss:120%", "0 < P < 100"),
    ("udp-loss@5s", "udp-loss@5s", "expected udp-loss:P%"),
    ("robot-stall@1s,,lsl-restart@2s", "robot-stall@1s,,lsl-restart@2s", "empty item"),
    ("udp-loss:5%,udp-loss:6%", "udp-loss:5%,udp-loss:6%", "give udp-loss once"),
])
def test_a_bad_item_is_refused_by_name(spec, quoted, says):
    with pytest.raises(FaultSpecError) as err:
        parse_faults(spec)
    assert repr(quoted) in str(err.value) and says in str(err.value)
