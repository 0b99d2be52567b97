"""The cuff controller firmware's entry point; MicroPython runs ``main.py`` after boot.

The loop reads the serial line, answers every request (``cuff_core``), checks the motors'
timers and the link timeout, and feeds the watchdog: if the loop ever hangs, the board
resets, and a reset switches every motor off.
"""

import time

import board
import cuff_core
from machine import WDT

#: Longest wait for bytes before the motors' timers are checked again.
POLL_MS = 2
#: The board resets if the loop has not come round for this long.
WATCHDOG_MS = 1000


def serve(port, controller, parser, watchdog) -> None:
    while True:
        data = port.read(POLL_MS)
        if data:
            for seq, command, payload in parser.feed(data):
                reply = controller.handle(seq, command, payload)
                if reply is not None:
                    port.write(cuff_core.encode_frame(seq, reply[0], reply[1]))
        controller.poll()
        watchdog.feed()


def main() -> None:
    motors = board.PwmMotors()  # first of all: every motor off
    clock = cuff_core.Clock32(time.ticks_us, time.ticks_diff)
    controller = cuff_core.Controller(motors, clock, board.START_LATENCY_US)
    try:
        serve(board.UsbSerial(), controller, cuff_core.FrameParser(), WDT(timeout=WATCHDOG_MS))
    finally:
        controller.reset()


if __name__ == "__main__":
    main()
