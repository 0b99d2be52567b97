"""The suites of every kind, run by ``pytest --errloop-device [KIND=]URL`` on that device.

The plugin keeps the suite of the device's kind and deselects the others.
"""

from errloop.testing import AmplifierSuite, CameraSuite, ManipulatorSuite, VibrotactileSuite


class TestAmplifier(AmplifierSuite):
    pass


class TestManipulator(ManipulatorSuite):
    pass


class TestVibrotactile(VibrotactileSuite):
    pass


class TestCamera(CameraSuite):
    pass
