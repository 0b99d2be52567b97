"""The reliable-request engine's keep-alive bookkeeping: when the oldest ping in flight
expires, the moment a link's reader must look again."""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from errloop.core.runtime.clock import VirtualClock
from errloop.devices.reliable import RequestEngine, counter

RTO_S = 0.1


@given(st.lists(st.tuples(st.floats(0.0, 100.0), st.booleans()), max_size=12),
       st.floats(0.0, 200.0))
def test_next_expiry_is_when_the_oldest_keep_alive_in_flight_expires(requests, now):
    engine = RequestEngine(VirtualClock(), RTO_S, counter(1), attempts=3)
    for sent, keep_alive in requests:
        pending = engine.register("PING", on_reply=(lambda p: None) if keep_alive else None)
        pending.sent = sent
    keep_alives = [sent for sent, keep_alive in requests if keep_alive]
    expiry = engine.next_expiry()
    assert expiry == (min(keep_alives) + RTO_S if keep_alives else None)
    expired = engine.expire(now)
    if expiry is None or now < expiry - 1e-9:  # nothing expires before next_expiry
        assert not expired
    left = engine.next_expiry()  # what expire() leaves expires no earlier than now
    assert left is None or left >= now - 1e-9
    assert all(p.on_reply is not None for p in expired)  # commands are waited for, not expired
