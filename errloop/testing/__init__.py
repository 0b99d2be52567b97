"""Device conformance kit: the behaviour every errloop device owes a session, as pytest suites.

One suite per device kind, each a test class to subclass:

- every kind (:class:`DeviceSuite`): construction does no I/O and calls before ``open`` raise
  ``DeviceClosedError``; ``open``/``close`` idempotent, reopen after close; ``close`` ends
  every thread the device started; ``open`` against a lost far side fails within its timeout.
- :class:`AmplifierSuite`: channel names and rate; samples stamped on the session clock
  (increasing, 1/rate apart, the newest near ``clock.now()``); ``read(timeout)`` on a silent
  stream returns empty within its timeout; a loss turns ``stream_state`` LOST and publishes a
  condition, the recovery publishes "ok" and marks ``gap_before``.
- :class:`ManipulatorSuite`: ``MovementOnset``/``ArrivalEvent`` with trial and cell on the
  session clock; off-grid cells refused; a protective stop is published, refuses moves and
  needs ``rearm()``; a lost link is published (``LINK_LOST``) and its recovery too.
- :class:`VibrotactileSuite`: random vibrations acknowledged (``VibrationStarted``: returned
  start time, sites, ``sent_t <= t``, ack latency bounded, near ``clock.now()``); directions
  map to their sites; unknown sites refused before sending; a silent controller or a lost
  link makes ``vibrate`` raise within its timeout, and the recovery is published.
- :class:`CameraSuite`: RGB ``uint8`` frames of the stated resolution, index and time
  increasing, stamped on the session clock (never ahead of ``clock.now()``, at most the rig's
  ``frame_age_s`` behind: the driver's queue); ``read`` on a silent camera raises
  ``TimeoutError`` within its timeout.

A suite takes its device from an ``errloop_rig`` fixture: a :class:`Rig` saying how to build
the device (``url()`` or ``build(context)``), how to start and stop its far side (an
emulator, a pty, an outlet), and, optionally, how to provoke faults (``silence``/``resume``,
``lose``/``restore``, ``protective_stop``). A check whose hook the rig does not provide skips,
naming the hook. Timing bounds come from the rig (``call_timeout_s``, ``slack_s``, ...).

Run the kit on your own driver, either way (the plugin is registered as ``pytest11`` and is
active wherever errloop is installed):

1. One fixture — in your tests::

       import pytest
       from errloop.testing import AmplifierSuite, Rig

       class BoardRig(Rig):
           kind = "amplifier"
           def start(self): self.board = start_my_board_emulator()
           def stop(self): self.board.close()
           def url(self): return f"myamp://{self.board.port}"
           def lose(self, device): self.board.unplug()
           def restore(self, device): self.board.plug_in()

       @pytest.fixture
       def errloop_rig():
           return BoardRig()

       class TestMyAmplifier(AmplifierSuite):
           pass

2. One command-line option — against a device that is already running::

       pytest --errloop-device amplifier=myamp:///dev/ttyUSB0

   runs the amplifier suite on that URL (``KIND=`` may be left out when only one kind knows
   the scheme); the fault checks skip, as that rig cannot provoke faults.

``examples/errloop-boardamp`` is a complete device package whose tests do the first.
"""

from errloop.testing.amplifier_suite import AmplifierSuite
from errloop.testing.bench import Bench
from errloop.testing.camera_suite import CameraSuite
from errloop.testing.device_suite import DeviceSuite
from errloop.testing.manipulator_suite import ManipulatorSuite
from errloop.testing.rig import Rig, URLRig
from errloop.testing.vibrotactile_suite import VibrotactileSuite

__all__ = [
    "AmplifierSuite",
    "Bench",
    "CameraSuite",
    "DeviceSuite",
    "ManipulatorSuite",
    "Rig",
    "URLRig",
    "VibrotactileSuite",
]
