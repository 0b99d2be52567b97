"""The conformance kit (errloop.testing) over every registered scheme, each against its emulator.

Checks a rig cannot provoke (no fault hook) skip, naming the hook.
"""

from __future__ import annotations

import pytest
from conformance_rigs import (
    BrainFlowRig,
    CuffRig,
    GenICamRig,
    LSLRig,
    PlaybackRig,
    RobotServerRig,
    SimManipulatorRig,
    URControllerRig,
    VideoFileRig,
    VirtualRig,
)

from errloop.devices.registry import BUILTIN_DEVICES
from errloop.testing import AmplifierSuite, CameraSuite, ManipulatorSuite, VibrotactileSuite

pytestmark = pytest.mark.timeout(120)

#: (kind, scheme) -> how to build its rig in a test's temporary folder.
RIGS = {
    ("amplifier", "sim"): lambda tmp: VirtualRig("amplifier", "sim://?seed=3"),
    ("amplifier", "lsl"): lambda tmp: LSLRig(),
    ("amplifier", "playback"): PlaybackRig,
    ("amplifier", "brainflow"): lambda tmp: BrainFlowRig(),
    ("manipulator", "sim"): lambda tmp: SimManipulatorRig(),
    ("manipulator", "ur5+udp"): lambda tmp: RobotServerRig(),
    ("manipulator", "ur5+rtde"): lambda tmp: URControllerRig(),
    ("vibrotactile", "sim"): lambda tmp: VirtualRig("vibrotactile"),
    ("vibrotactile", "serial"): lambda tmp: CuffRig("serial", tmp),
    ("vibrotactile", "can"): lambda tmp: CuffRig("can", tmp),
    ("camera", "sim"): lambda tmp: VirtualRig("camera", "sim://?width=160&height=120"),
    ("camera", "opencv"): VideoFileRig,
    ("camera", "genicam"): lambda tmp: GenICamRig(),
}
#: Schemes that need Debian packages (tests/system-packages.txt).
NEEDS = {("camera", "sim"): ("libegl1", "libgl1-mesa-dri")}


def test_every_registered_scheme_has_a_rig():
    assert set(RIGS) == set(BUILTIN_DEVICES)


def rig_params(kind: str) -> list:
    return [pytest.param((kind, scheme), id=scheme,
                         marks=[pytest.mark.system_packages(*NEEDS.get((kind, scheme), ()))])
            for (k, scheme) in RIGS if k == kind]


@pytest.fixture
def errloop_rig(request, tmp_path):
    return RIGS[request.param](tmp_path)


@pytest.mark.parametrize("errloop_rig", rig_params("amplifier"), indirect=True)
class TestAmplifiers(AmplifierSuite):
    pass


@pytest.mark.parametrize("errloop_rig", rig_params("manipulator"), indirect=True)
class TestManipulators(ManipulatorSuite):
    pass


@pytest.mark.parametrize("errloop_rig", rig_params("vibrotactile"), indirect=True)
class TestVibrotactiles(VibrotactileSuite):
    pass


@pytest.mark.parametrize("errloop_rig", rig_params("camera"), indirect=True)
class TestCameras(CameraSuite):
    pass
