import sys
import textwrap

import pytest

from errloop.cli.main import main
from errloop.core.runtime.clock import VirtualClock
from errloop.core.runtime.events import EventBus
from errloop.devices.base import DeviceContext
from errloop.devices.registry import (
    available_devices,
    broken_plugins,
    create_device,
    resolve,
)
from errloop.devices.url import DeviceURL, DeviceURLError
from errloop.sims.devices.amplifier import SimAmplifier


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
    # the robot server reports every 40 ms at rest: a link timeout must span several reports
    with pytest.raises(DeviceURLError, match=r"'link_timeout_s'=0.05: expected 0.12-60 s"):
        create_device("manipulator",
                      "ur5+udp://127.0.0.1:30010?key=lab-secret&link_timeout_s=0.05", context)


def test_out_of_tree_plugin_is_discovered(tmp_path, monkeypatch, context):
    """A package that only declares an entry point in errloop.devices is picked up."""
    pkg = tmp_path / "acme_amp.py"
    pkg.write_text(textwrap.dedent('''
        from errloop.sims.devices.amplifier import SimAmplifier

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


def _plugin(tmp_path, monkeypatch, module: str, source: str, entry: str) -> None:
    """A distribution on sys.path that declares ``entry`` in errloop.devices."""
    (tmp_path / f"{module}.py").write_text(source)
    dist = tmp_path / f"{module}-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text(
        f"Metadata-Version: 2.1\nName: {module.replace('_', '-')}\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text(f"[errloop.devices]\n{entry}\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, module, raising=False)


def test_plugin_may_not_shadow_a_builtin(tmp_path, monkeypatch, context):
    _plugin(tmp_path, monkeypatch, "shadow_amp",
            "from errloop.sims.devices.amplifier import SimAmplifier\n"
            "class Shadow(SimAmplifier):\n    scheme = 'sim'\n", "sim = shadow_amp:Shadow")
    [broken] = broken_plugins()
    assert broken.origin == "shadow-amp" and "already taken" in broken.reason
    assert isinstance(create_device("amplifier", "sim://", context), SimAmplifier)


@pytest.mark.parametrize("source", [
    "import no_such_module_anywhere\n",
    "raise RuntimeError('licence server unreachable')\n",
    "def broken(:\n",
    "class NotADevice:\n    pass\n",
])
def test_a_broken_plugin_fails_only_the_configs_that_use_it(tmp_path, monkeypatch, context,
                                                            source):
    _plugin(tmp_path, monkeypatch, "broken_amp", source, "brk = broken_amp:NotADevice")
    assert ("amplifier", "sim") in {(e.kind, e.scheme) for e in available_devices()}
    assert isinstance(create_device("amplifier", "sim://", context), SimAmplifier)
    [broken] = broken_plugins()
    assert (broken.name, broken.origin) == ("brk", "broken-amp") and broken.reason
    with pytest.raises(DeviceURLError, match=r"'brk' \(broken_amp:NotADevice, broken-amp\) "
                       r"is broken: "):
        create_device("amplifier", "brk://x", context)


def test_devices_command_lists_a_broken_plugin_with_its_reason(tmp_path, monkeypatch, capsys):
    _plugin(tmp_path, monkeypatch, "broken_amp", "raise RuntimeError('no licence')\n",
            "brk = broken_amp:Amp")
    assert main(["devices"]) == 0
    out = capsys.readouterr().out
    assert "sim://" in out and "broken plugins" in out
    assert "brk://" in out and "RuntimeError: no licence" in out and "[broken-amp]" in out
