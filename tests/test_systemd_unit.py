"""The shipped systemd unit and udev rules: systemd's own checks, and the settings the robot relies on."""

from __future__ import annotations

import ipaddress

import re
import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import pytest

from pfd.config import load_config

SYSTEMD_DIR = Path(__file__).resolve().parent.parent / "systemd"
UNIT = SYSTEMD_DIR / "pfd.service"
RULES = SYSTEMD_DIR / "60-pfd.rules"

Unit = dict[str, dict[str, list[str]]]
Rule = list[tuple[str, str, str]]


def parse_unit(text: str) -> Unit:
    """Section -> key -> every value in file order (DeviceAllow=, Wants= and others repeat)."""
    unit: Unit = defaultdict(lambda: defaultdict(list))
    section = ""
    for number, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1]
            continue
        key, sep, value = line.partition("=")
        assert sep and section and not line.endswith("\\"), f"line {number} is not a Key=value in a section: {raw!r}"
        unit[section][key.strip()].append(value.strip())
    return unit


def seconds(value: str) -> float:
    """A systemd time span as this unit writes them (``2s``, ``500ms``, ``2min``)."""
    match = re.fullmatch(r"(\d+(?:\.\d+)?)(ms|s|min)?", value)
    assert match, f"unexpected time span {value!r}"
    return float(match.group(1)) * {"ms": 1e-3, "s": 1.0, None: 1.0, "min": 60.0}[match.group(2)]


@pytest.fixture(scope="module")
def unit() -> Unit:
    return parse_unit(UNIT.read_text())


def one(unit: Unit, section: str, key: str) -> str:
    values = unit[section][key]
    assert len(values) == 1, f"{key}= is set {len(values)} times in [{section}]"
    return values[0]


def words(unit: Unit, section: str, key: str) -> list[str]:
    return [word for value in unit[section][key] for word in value.split()]


def pfd_script() -> str:
    """The installed ``pfd`` console script of this Python environment."""
    found = shutil.which("pfd") or shutil.which("pfd", path=str(Path(sys.executable).parent))
    assert found, "the pfd console script is not installed: pip install -e ."
    return found


def unit_copy(tmp_path: Path) -> Path:
    """The shipped unit with only ExecStart's executable replaced by this environment's pfd."""
    text = UNIT.read_text()
    assert text.count("ExecStart=/usr/local/bin/pfd ") == 1
    path = tmp_path / "pfd.service"
    path.write_text(text.replace("ExecStart=/usr/local/bin/pfd ", f"ExecStart={pfd_script()} "))
    return path


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(args, check=False, capture_output=True, text=True, timeout=60)


needs_systemd_analyze = pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed (.ci/systemd-deps installs it)")


@needs_systemd_analyze
def test_systemd_analyze_verify_accepts_the_unit(tmp_path: Path) -> None:
    result = run("systemd-analyze", "verify", str(unit_copy(tmp_path)))
    ours = [line for line in (result.stdout + result.stderr).splitlines() if "pfd.service" in line]
    assert result.returncode == 0, result.stdout + result.stderr
    assert ours == []


@needs_systemd_analyze
def test_verify_would_catch_a_mistake(tmp_path: Path) -> None:
    """The check above can fail: an unknown key is reported against pfd.service."""
    path = unit_copy(tmp_path)
    path.write_text(path.read_text().replace("UMask=0027", "UMask=0027\nProtectSytem=strict"))
    result = run("systemd-analyze", "verify", str(path))
    assert any("pfd.service" in line and "ProtectSytem" in line for line in (result.stdout + result.stderr).splitlines())


@needs_systemd_analyze
def test_security_exposure_stays_low(tmp_path: Path) -> None:
    result = run("systemd-analyze", "security", "--offline=yes", "--no-pager", str(unit_copy(tmp_path)))
    if "offline" in result.stderr and result.returncode != 0:
        pytest.skip("this systemd-analyze has no --offline")
    match = re.search(r"Overall exposure level for pfd\.service: (\d+\.\d)", result.stdout)
    assert match, result.stdout + result.stderr
    assert float(match.group(1)) <= 2.0


def test_the_service_notifies_and_is_watched(unit: Unit) -> None:
    cfg = load_config(None)
    assert one(unit, "Service", "Type") == "notify"
    assert one(unit, "Service", "NotifyAccess") == "main"
    watchdog = seconds(one(unit, "Service", "WatchdogSec"))
    # The loop pings at half the interval; a few ticks late must not kill the daemon.
    assert 10 / cfg.loop.rate_hz < watchdog / 2 and watchdog <= 10
    assert one(unit, "Service", "ExecStart") == "/usr/local/bin/pfd run --config /etc/pfd/pfd.toml"


def test_restarts_on_failure_but_not_on_a_bad_config(unit: Unit) -> None:
    assert one(unit, "Service", "Restart") == "on-failure"
    assert seconds(one(unit, "Service", "RestartSec")) > 0
    assert "2" in words(unit, "Service", "RestartPreventExitStatus")
    assert seconds(one(unit, "Unit", "StartLimitIntervalSec")) > 0
    assert int(one(unit, "Unit", "StartLimitBurst")) >= 1
    assert one(unit, "Service", "KillSignal") == "SIGTERM"
    assert seconds(one(unit, "Service", "TimeoutStopSec")) <= 10


def test_runs_unprivileged_with_the_device_groups(unit: Unit) -> None:
    assert one(unit, "Service", "User") == "pfd"
    assert one(unit, "Service", "Group") == "pfd"
    assert {"dialout", "plugdev"} <= set(words(unit, "Service", "SupplementaryGroups"))
    assert one(unit, "Service", "CapabilityBoundingSet") == ""
    assert one(unit, "Service", "NoNewPrivileges") == "yes"


def test_hardening_leaves_the_serial_and_usb_devices_reachable(unit: Unit) -> None:
    service = unit["Service"]
    assert service["PrivateDevices"] == []
    assert one(unit, "Service", "ProtectSystem") == "strict"
    assert one(unit, "Service", "ProtectHome") == "yes"
    assert one(unit, "Service", "DevicePolicy") == "closed"
    allowed = {tuple(value.split()) for value in service["DeviceAllow"]}
    assert {("char-ttyUSB", "rw"), ("char-ttyACM", "rw"), ("char-usb_device", "rw")} <= allowed
    families = set(words(unit, "Service", "RestrictAddressFamilies"))
    assert {"AF_UNIX", "AF_INET", "AF_INET6", "AF_NETLINK"} == families
    # The serial device groups exist only once their drivers are loaded: the unit loads them first.
    for module in ("usbserial", "cdc_acm"):
        assert f"modprobe@{module}.service" in words(unit, "Unit", "Wants")
        assert f"modprobe@{module}.service" in words(unit, "Unit", "After")


def _bytes(size: str) -> int:
    units = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30}
    return int(size[:-1]) * units[size[-1]] if size[-1] in units else int(size)


def test_memory_tasks_proc_and_addresses_are_bounded(unit: Unit) -> None:
    """A leak or a runaway input is stopped by the kernel; /proc shows pfd itself only; IP traffic reaches
    this computer and the subnet of the configured base, nothing wider."""
    assert 256 << 20 <= _bytes(one(unit, "Service", "MemoryHigh")) < _bytes(one(unit, "Service", "MemoryMax")) <= 2 << 30
    assert 16 <= int(one(unit, "Service", "TasksMax")) <= 256
    assert one(unit, "Service", "ProcSubset") == "pid" and one(unit, "Service", "ProtectProc") == "invisible"
    assert one(unit, "Service", "IPAddressDeny") == "any"
    allowed = words(unit, "Service", "IPAddressAllow")
    base = ipaddress.ip_address(load_config(None).robulab.host)
    nets = [ipaddress.ip_network(a) for a in allowed if a != "localhost"]
    assert "localhost" in allowed and any(base in n for n in nets)
    assert all(n.prefixlen >= 24 for n in nets)  # the robot's own subnet, not every private range


def test_writable_directories_match_the_configuration_defaults(unit: Unit) -> None:
    cfg = load_config(None)
    state = words(unit, "Service", "StateDirectory")
    runtime = words(unit, "Service", "RuntimeDirectory")
    assert "pfd" in state and "pfd" in runtime
    assert "pfd" in words(unit, "Service", "ConfigurationDirectory")
    assert Path(cfg.telemetry.directory).is_relative_to("/var/lib/pfd")
    assert str(Path(cfg.telemetry.directory).relative_to("/var/lib")) in state
    assert Path(cfg.service.status_socket).parent == Path("/run/pfd")


RULE_ITEM = re.compile(r'\s*([A-Z_]+(?:\{[^}]+\})?)\s*(==|!=|\+=|-=|:=|=)\s*"([^"]*)"\s*(?:,|$)')
MATCH_KEYS = {"SUBSYSTEM", "KERNEL", "ACTION", "ATTR", "ATTRS", "ENV"}
ASSIGN_KEYS = {"SYMLINK": {"+="}, "GROUP": {"=", ":="}, "MODE": {"=", ":="}, "ATTR": {"="}}


def parse_rules(text: str) -> list[Rule]:
    """Each rule line as (key, operator, value) items, checked to be made of known keys and operators only."""
    rules = []
    for number, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        items, position = [], 0
        while position < len(line):
            match = RULE_ITEM.match(line, position)
            assert match, f"line {number}: cannot parse {line[position:]!r}"
            items.append(match.groups())
            position = match.end()
        for key, op, _ in items:
            base = key.split("{")[0]
            if op in ("==", "!="):
                assert base in MATCH_KEYS, f"line {number}: {key} is not a match key"
            else:
                assert op in ASSIGN_KEYS.get(base, set()), f"line {number}: {key}{op} is not an assignment pfd uses"
        rules.append(items)
    return rules


@pytest.fixture(scope="module")
def rules() -> list[Rule]:
    return parse_rules(RULES.read_text())


def values(rule: Rule, key: str, op: str) -> list[str]:
    return [value for k, o, value in rule if k == key and o == op]


@pytest.mark.parametrize("name", ["pfd-biclops", "pfd-s300"])
def test_each_adapter_gets_a_stable_name_by_vendor_product_and_serial(rules: list[Rule], name: str) -> None:
    [rule] = [rule for rule in rules if name in values(rule, "SYMLINK", "+=")]
    assert values(rule, "SUBSYSTEM", "==") == ["tty"]
    assert re.fullmatch(r"[0-9a-f]{4}", values(rule, "ATTRS{idVendor}", "==")[0])
    assert re.fullmatch(r"[0-9a-f]{4}", values(rule, "ATTRS{idProduct}", "==")[0])
    [serial] = values(rule, "ATTRS{serial}", "==")
    assert serial.startswith("FILL_IN_"), "the shipped rules carry a placeholder the installer replaces"
    assert values(rule, "GROUP", "=") == ["dialout"]
    assert values(rule, "MODE", "=") == ["0660"]


def test_the_two_adapters_are_told_apart(rules: list[Rule]) -> None:
    serials = [values(rule, "ATTRS{serial}", "==")[0] for rule in rules if values(rule, "SYMLINK", "+=")]
    assert len(serials) == 2 and len(set(serials)) == 2


def test_kinects_are_open_to_plugdev(rules: list[Rule]) -> None:
    usb = [rule for rule in rules if values(rule, "SUBSYSTEM", "==") == ["usb"]]
    products = {values(rule, "ATTR{idProduct}", "==")[0] for rule in usb}
    assert {"02c4", "02d8", "02d9"} <= products  # Kinect v2, as libfreenect2 lists them
    assert {"02b0", "02ad", "02ae", "02c2", "02be", "02bf"} <= products  # Kinect v1 parts
    for rule in usb:
        assert values(rule, "ATTR{idVendor}", "==") == ["045e"]
        assert values(rule, "GROUP", "=") == ["plugdev"]
        assert values(rule, "MODE", "=") == ["0660"]


def test_rules_grant_nothing_beyond_the_service_groups(rules: list[Rule], unit: Unit) -> None:
    groups = {value for rule in rules for value in values(rule, "GROUP", "=")}
    assert groups <= set(words(unit, "Service", "SupplementaryGroups"))
    assert all(not any(key == "TAG" for key, _, _ in rule) for rule in rules)
    assert all(values(rule, "MODE", "=") == ["0660"] for rule in rules)


def test_the_rule_parser_rejects_malformed_lines() -> None:
    with pytest.raises(AssertionError, match="cannot parse"):
        parse_rules('SUBSYSTEM=="tty", GROUP=dialout')
    with pytest.raises(AssertionError, match="not an assignment"):
        parse_rules('SUBSYSTEM=="tty", SYMLINK="pfd-s300"')


def udevadm_verify_available() -> bool:
    if shutil.which("udevadm") is None:
        return False
    return run("udevadm", "verify", "--help").returncode == 0


@pytest.mark.skipif(not udevadm_verify_available(), reason="udevadm verify needs systemd 254 or newer")
def test_udevadm_verify_accepts_the_rules() -> None:
    result = run("udevadm", "verify", str(RULES))
    assert result.returncode == 0, result.stdout + result.stderr
