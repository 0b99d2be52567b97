"""errloop driver for the BoardAmp-8 serial EEG board, with a board emulator on a pty.

:mod:`.framing` is the wire format, :mod:`.amplifier` the errloop driver (scheme
``boardamp``), :mod:`.emulator` a board on the far end of a pseudo-terminal for tests and demos.
"""
