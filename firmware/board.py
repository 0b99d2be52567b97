"""The board: pin map, motor drivers and the USB serial line (Raspberry Pi Pico, MicroPython).

Everything specific to the hardware is here; the protocol is ``cuff_core``. The pin map
and the wiring are drawn in README.md.
"""

import select
import sys

import micropython
from machine import PWM, Pin

#: GPIO driving the gate of each motor's transistor, in site-bit order (bit 0 first):
#: right_wrist, left_wrist, left_ankle, right_ankle (docs/cuff-protocol.md, site mask).
MOTOR_PINS = (2, 3, 4, 5)
#: PWM carrier: above hearing, well below what a logic-level MOSFET switches cleanly.
PWM_HZ = 20000
#: Full intensity (255). Lower it when the motor supply exceeds the motor's rated voltage:
#: the mean voltage is supply * duty.
MAX_DUTY_U16 = 65535
#: Added to a VIBRATE's start stamp: set it to the motor's lag time (datasheet) to stamp
#: when the motor is felt rather than when its drive was switched on.
START_LATENCY_US = 0
#: Longest read of the serial line in one go (bytes).
READ_CHUNK = 64


class PwmMotors:
    """Four ERM motors, each on a PWM pin through a low-side transistor.

    Construction switches every drive off first: with the gates' pull-down resistors the
    motors are also off while the board is in reset or booting. Without current sensing
    a stalled motor cannot be told from a turning one, so ``on`` always reports success.
    """

    def __init__(self, pins=MOTOR_PINS, freq=PWM_HZ, max_duty=MAX_DUTY_U16) -> None:
        self._pwms = []
        for pin in pins:
            pwm = PWM(Pin(pin, Pin.OUT))
            pwm.duty_u16(0)
            pwm.freq(freq)
            self._pwms.append(pwm)
        self._on = [False] * len(pins)
        self.count = len(pins)
        self.max_duty = max_duty

    def on(self, index: int, intensity: int, duration_ms: int) -> bool:
        self._pwms[index].duty_u16(intensity * self.max_duty // 255)
        self._on[index] = True
        return True

    def off(self, index: int) -> None:
        self._pwms[index].duty_u16(0)
        self._on[index] = False

    def running(self, index: int) -> bool:
        return self._on[index]


class UsbSerial:
    """The USB CDC serial line as raw bytes (the REPL's Ctrl-C is turned off: 0x03 is data)."""

    def __init__(self) -> None:
        micropython.kbd_intr(-1)
        self._in, self._out = sys.stdin.buffer, sys.stdout.buffer
        self._poll = select.poll()
        self._poll.register(sys.stdin, select.POLLIN)

    def read(self, timeout_ms: int) -> bytes:
        """The bytes that arrived, waiting up to ``timeout_ms`` for the first one."""
        data = b""
        wait = timeout_ms
        while len(data) < READ_CHUNK and self._poll.poll(wait):
            data += self._in.read(1)
            wait = 0
        return data

    def write(self, data: bytes) -> None:
        self._out.write(data)
