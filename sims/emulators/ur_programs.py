"""The programs of the simulated UR controller: loading, playing, and scripts from clients.

A program is URScript run by :class:`~errloop.sims.emulators.ur_script_program.ScriptProgram`
on the controller's backend. The dashboard loads one by name; a client interface (30001-30003)
sends program text, which replaces the running program once it is complete and the sender
paused, as on the robot. Program messages (``textmsg``, runtime exceptions) go to the primary
and secondary clients. The controller (``SimURController``) provides the state this works on.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

from errloop.sims.emulators.ur_connections import ClientConn
from errloop.sims.emulators.ur_primary import runtime_exception_message, script_complete
from errloop.sims.emulators.ur_primary import text_message as primary_text_message
from errloop.sims.emulators.ur_script_program import ProgramState, ScriptProgram
from errloop.sims.emulators.urscript import ScriptSyntaxError

__all__ = ["MAX_SCRIPT_BYTES", "SCRIPT_QUIET_S", "ProgramHost"]

log = logging.getLogger(__name__)

#: A program sent to a client interface runs when it is complete and no bytes came for this long.
SCRIPT_QUIET_S = 0.02
MAX_SCRIPT_BYTES = 1 << 20


class ProgramHost:
    """The program part of the simulated controller (a mixin of ``SimURController``)."""

    # provided by the controller
    _lock: threading.RLock
    _conns: list[ClientConn]
    _written_at: dict[str, float]
    backend: Any
    clock: Any
    inputs: dict[str, Any]
    registers: dict[str, Any]
    rate: float
    robot_mode: str
    program: ScriptProgram | None
    programs: dict[str, str]
    program_log: list[tuple[float, str, str]]
    _send: Callable[[ClientConn, bytes], None]
    _drop: Callable[[ClientConn, str | None], None]
    safe: Callable[[], bool]

    @property
    def program_running(self) -> bool:
        program = self.program
        return program is not None and program.state is ProgramState.PLAYING

    def load_program(self, source: str, name: str) -> ScriptProgram:
        """Replace the running program and play the new one (raises on a syntax error)."""
        program = ScriptProgram(
            source,
            name,
            self.backend,
            self.inputs,
            self.registers,
            1.0 / self.rate,
            written_at=lambda n: self._written_at.get(n, 0.0),
            on_message=self._program_message,
        )
        with self._lock:
            if self.program is not None:
                self.program.stop()
            self.program = program
        return program

    def load_named_program(self, name: str) -> ScriptProgram:
        """The dashboard's ``load``: a program of :attr:`programs` (FileNotFoundError)."""
        if name not in self.programs:
            raise FileNotFoundError(name)
        program = self.load_program(self.programs[name], name.rsplit(".", 1)[0])
        program.pause()  # loaded, not yet playing
        return program

    def reload_program(self) -> ScriptProgram:
        """``play`` after a program ended starts it again from the top."""
        assert self.program is not None
        return self.load_program(self.program.source, self.program.name)

    def _program_message(self, text: str, source: str, line: int | None = None) -> None:
        """Log a program message and send it to the primary/secondary clients."""
        t = float(self.backend.now())
        log.info("program %s: %s", source, text)
        self.program_log.append((t, source, text))
        if source == "runtime":
            if line is None:
                error = None if self.program is None else self.program.error
                line = 0 if error is None else error.line
            package = runtime_exception_message(t, line, 0, text)
        else:
            package = primary_text_message(t, text)
        for conn in self._script_conns():
            if conn.kind in ("primary", "secondary"):
                self._send(conn, package)

    def _script_conns(self) -> list[ClientConn]:
        with self._lock:
            return [c for c in self._conns if c.kind != "rtde"]

    def _script_received(self, conn: ClientConn, data: bytes) -> bool:
        """Program text on a client interface (b"": the client closed; False then); it runs
        once complete and the sender paused (:meth:`poll_scripts`)."""
        if not data:
            self._take_script(conn, closing=True)
            with self._lock:
                self._drop(conn, None)
            return False
        conn.script += data
        conn.script_at = self.clock.now()
        if len(conn.script) > MAX_SCRIPT_BYTES:
            log.warning("script from %s longer than %d bytes: dropped", conn.peer, MAX_SCRIPT_BYTES)
            conn.script.clear()
        return True

    def poll_scripts(self) -> bool:
        """Run each program text whose sender paused; True while one is still arriving (the
        I/O then looks again within :data:`SCRIPT_QUIET_S`)."""
        receiving = [c for c in self._script_conns() if c.script]
        for conn in receiving:
            self._take_script(conn)
        return any(c.script for c in receiving)

    def _take_script(self, conn: ClientConn, closing: bool = False) -> None:
        if not conn.script:
            return
        text = conn.script.decode("utf-8", "replace")
        quiet = self.clock.now() - conn.script_at >= SCRIPT_QUIET_S
        if not (closing or (quiet and script_complete(text))):
            return
        conn.script.clear()
        log.debug("%d bytes of script from %s client %s", len(text), conn.kind, conn.peer)
        self.run_script(text)

    def run_script(self, text: str) -> ScriptProgram | None:
        """Script text from a client interface replaces the running program, as on the robot.

        A program that is not URScript stops the running one and is reported as the robot
        reports it (a runtime exception message naming the line); it returns None.
        """
        with self._lock:
            try:
                program = self.load_program(text, _program_name(text))
            except ScriptSyntaxError as exc:
                if self.program is not None:
                    self.program.stop()
                self._program_message(f"syntax error: {exc}", "runtime", exc.line)
                return None
            if self.robot_mode != "RUNNING" or not self.safe():
                program.stop()
                self._program_message("the robot cannot run a program now", "runtime", 0)
            return program


def _program_name(text: str) -> str:
    """What ``programState`` calls a script: its first ``def``, as the controller does."""
    for line in text.splitlines():
        words = line.split()
        if len(words) > 1 and words[0] == "def":
            return words[1].split("(", 1)[0]
    return "script"
