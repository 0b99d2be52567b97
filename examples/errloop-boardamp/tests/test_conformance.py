"""The errloop conformance kit's amplifier suite on the BoardAmp-8 driver."""

from errloop.testing import AmplifierSuite


class TestBoardAmplifier(AmplifierSuite):
    pass
