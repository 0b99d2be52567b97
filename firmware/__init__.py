"""Reference firmware of the cuff controller board (MicroPython, RP2040; see README.md).

Copy ``cuff_core.py``, ``board.py`` and ``main.py`` onto the board. On the host,
``cuff_core`` is also the emulator's controller logic
(:mod:`errloop.sims.emulators.cuff_controller`).
"""
