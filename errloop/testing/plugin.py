"""The kit as a pytest plugin (entry point ``pytest11``; loaded wherever errloop is installed).

It adds ``--errloop-device [KIND=]URL`` — the suite of that device's kind runs against a
device whose far side is already there (hardware, an emulator started by hand) — and the
``errloop_rig`` fixture that option fills. A test module that defines its own ``errloop_rig``
fixture overrides it (see :mod:`errloop.testing`). ``pytest -p no:errloop`` leaves it out.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from errloop.testing.rig import Rig, URLRig, parse_device_option

RIG_KEY = pytest.StashKey[URLRig]()
#: The test module that runs the suites on the ``--errloop-device`` rig.
URL_SUITES = str(Path(__file__).with_name("url_suites.py"))


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("errloop", "errloop device conformance kit")
    group.addoption(
        "--errloop-device", metavar="[KIND=]URL", default=None,
        help="run the errloop conformance suite of KIND (amplifier, manipulator, vibrotactile, "
             "camera) on the device at URL, e.g. amplifier=myamp:///dev/ttyUSB0; KIND= may be "
             "left out when only one kind knows the scheme")


def pytest_configure(config: pytest.Config) -> None:
    value = config.getoption("errloop_device")
    if not value:
        return
    try:
        config.stash[RIG_KEY] = parse_device_option(value)
    except ValueError as exc:
        raise pytest.UsageError(str(exc)) from None
    if config.args_source is pytest.Config.ArgsSource.ARGS:
        config.args.append(URL_SUITES)  # besides the tests named on the command line
    else:
        config.args = [URL_SUITES]  # instead of the project's testpaths


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Keep, of the option's suites, the one of the device's kind."""
    rig = config.stash.get(RIG_KEY, None)
    if rig is None:
        return
    deselected = [item for item in items if str(item.path) == URL_SUITES
                  and getattr(item.cls, "kind", rig.kind) != rig.kind]
    if deselected:
        config.hook.pytest_deselected(items=deselected)
        items[:] = [item for item in items if item not in deselected]


@pytest.fixture
def errloop_rig(request: pytest.FixtureRequest) -> Rig:
    """The rig of ``--errloop-device``; define your own ``errloop_rig`` fixture to replace it."""
    rig = request.config.stash.get(RIG_KEY, None)
    if rig is None:
        pytest.fail("no errloop rig: define an errloop_rig fixture returning an "
                    "errloop.testing.Rig, or pass --errloop-device [KIND=]URL", pytrace=False)
    return rig
