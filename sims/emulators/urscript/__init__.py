"""A URScript interpreter for the simulated UR controller.

:func:`~.parser.parse` turns program text into a syntax tree, :class:`~.interpreter.Interpreter`
runs it cycle by cycle with threads scheduled as on the controller, :func:`~.builtins.builtins_for`
gives it the built-in functions on a :class:`~.robot.ScriptRobot` (the controller's arm and
registers). Errors name the line: :class:`~.lexer.ScriptSyntaxError` when the text is not
URScript, :class:`~.values.ScriptRuntimeError` when the program fails while running.
"""

from errloop.sims.emulators.urscript.builtins import builtins_for
from errloop.sims.emulators.urscript.interpreter import Builtin, Interpreter
from errloop.sims.emulators.urscript.lexer import ScriptSyntaxError
from errloop.sims.emulators.urscript.robot import ScriptRobot
from errloop.sims.emulators.urscript.values import Pose, ScriptRuntimeError

__all__ = [
    "Builtin",
    "Interpreter",
    "Pose",
    "ScriptRobot",
    "ScriptRuntimeError",
    "ScriptSyntaxError",
    "builtins_for",
]
