"""What tests of the UDP robot link share: the lab's shared key and a robot server process."""

from __future__ import annotations

import contextlib

from errloop.sims.emulators.robot_server_process import robot_server_process

KEY = b"lab-shared-secret"


@contextlib.contextmanager
def robot_server(tmp_path, *args):
    """``errloop robot-server`` in its own process (as on the robot PC): (process, port)."""
    key_file = tmp_path / "key"
    key_file.write_text(KEY.decode())
    with robot_server_process(key_file, *args) as running:
        yield running
