import sys
import textwrap

import pytest

from errloop.core.clock import VirtualClock
from errloop.core.events import EventBus
from errloop.devices.base import DeviceContext
from errloop.devices.registry import available_devices, create_device, resolve
from errloop.devices.url import DeviceURL, DeviceURLError
from errloop.sims.amplifier import SimAmplifier


@pytest.fixture
def context():
    return DeviceContext(clock=VirtualClock(), bus=EventBus())


def test_url_parsing():
    url = DeviceURL.parse("ur5+udp://127.0.0.1:30010?watchdog_ms=250")
    assert (url.scheme, url.host, url.port) == ("ur5+udp", "127.0.0.1", 30010)
    assert url.param("watchdog_ms", int) == 250
    serial = DeviceURL.parse("serial:///dev/ttyUSB0?baud=115200")
    assert serial.path == "/dev/ttyUSB0" and serial.param("baud", int) == 115200


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        ("no-scheme", "expected 'scheme://"),
        ("udp://host:99999", "port"),
        ("sim://?a=1&a=2", "given twice"),
    ],
)
def test_url_errors_name_the_url(raw, message):
    with pytest.raises(DeviceURLError, match=message) as info:
        DeviceURL.parse(raw)
    assert repr(raw) in str(info.value)


def test_resolve_builtin(context):
    cls, url = resolve("amplifier", "sim://?subject=S03")
    assert cls is SimAmplifier
    device = create_device("amplifier", url, context)
    assert isinstance(device, SimAmplifier) and device.generator.subject == "S03"


def test_unknown_scheme_lists_known_ones():
    with pytest.raises(DeviceURLError, match=r"no amplifier is registered for scheme 'nope'.*sim://"):
        resolve("amplifier", "nope://x")


def test_bad_parameters(context):
    with pytest.raises(DeviceURLError, match=r"unknown parameter\(s\) \['subjetc'\]"):
        create_device("amplifier", "sim://?subjetc=S01", context)
    with pytest.raises(DeviceURLError, match=r"'rate'='fast': expected float"):
        create_device("amplifier", "sim://?rate=fast", context)
    with pytest.raises(ValueError, match="unknown device kind"):
        resolve("toaster", "sim://")


def test_device_lifecycle_is_idempotent(context):
    device = create_device("vibrotactile", "sim://", context)
    with pytest.raises(RuntimeError, match="not open"):
        device.vibrate(["left_wrist"], 1.0)
    with device:
        assert device.is_open
    device.close()
    device.close()
    assert not device.is_open


def test_out_of_tree_plugin_is_discovered(tmp_path, monkeypatch, context):
    """A package that only declares an entry point in errloop.devices is picked up."""
    pkg = tmp_path / "acme_amp.py"
    pkg.write_text(textwrap.dedent('''
        from errloop.sims.amplifier import SimAmplifier

        class AcmeAmplifier(SimAmplifier):
            scheme = "acme"
            summary = "ACME test amplifier"
    '''))
    dist = tmp_path / "acme_amp-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: acme-amp\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[errloop.devices]\nacme = acme_amp:AcmeAmplifier\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    entries = {(e.kind, e.scheme): e for e in available_devices()}
    assert entries[("amplifier", "acme")].origin == "acme-amp"
    device = create_device("amplifier", "acme://?subject=S02", context)
    assert type(device).__name__ == "AcmeAmplifier"
    sys.modules.pop("acme_amp", None)


def test_plugin_may_not_shadow_a_builtin(tmp_path, monkeypatch):
    (tmp_path / "shadow_amp.py").write_text(
        "from errloop.sims.amplifier import SimAmplifier\n"
        "class Shadow(SimAmplifier):\n    scheme = 'sim'\n"
    )
    dist = tmp_path / "shadow_amp-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: shadow-amp\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[errloop.devices]\nsim = shadow_amp:Shadow\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(DeviceURLError, match="already taken"):
        available_devices()
    sys.modules.pop("shadow_amp", None)
