"""systemd/: the install script runs into a throwaway root (offline, the dependencies taken from
this environment), the unit passes `systemd-analyze verify`, and the unit keeps what the robot
needs (notify, watchdog, the device access of the serial adapter, USB and CAN)."""

from __future__ import annotations

import configparser
import shutil
import subprocess
import sysconfig
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SYSTEMD = REPO / "systemd"


def unit_directives(path: Path) -> dict[str, list[str]]:
    """``Section.Key`` -> every value given (DeviceAllow= may repeat)."""
    out: dict[str, list[str]] = {}
    section = ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        out.setdefault(f"{section}.{key.strip()}", []).append(value.strip())
    return out


def test_the_unit_has_what_the_robot_needs() -> None:
    d = unit_directives(SYSTEMD / "roomnav.service")
    one = {k: v[-1] for k, v in d.items()}
    assert one["Service.Type"] == "notify" and one["Service.Restart"] == "on-failure"
    assert one["Service.WatchdogSec"] and one["Unit.StartLimitIntervalSec"] and one["Unit.StartLimitBurst"]
    assert one["Service.User"] == "roomnav" and one["Service.RuntimeDirectory"] == "roomnav"
    assert set(one["Service.SupplementaryGroups"].split()) == {"dialout", "video", "plugdev"}
    assert set(one["Service.RestrictAddressFamilies"].split()) == {"AF_UNIX", "AF_CAN", "AF_NETLINK"}
    allowed = {v.split()[0] for v in d["Service.DeviceAllow"]}
    assert {"char-ttyUSB", "char-usb_device", "char-video4linux"} <= allowed
    assert "Service.PrivateDevices" not in d
    assert one["Service.ExecStart"].startswith("/opt/roomnav/venv/bin/roomnav run --config /etc/roomnav/")


def test_network_and_udev_files() -> None:
    net = configparser.ConfigParser()
    net.optionxform = str  # type: ignore[assignment,method-assign]
    net.read(SYSTEMD / "80-can0.network")
    assert net["Match"]["Name"] == "can0" and net["CAN"]["BitRate"] and net["CAN"]["RestartSec"]
    rules = (SYSTEMD / "99-roomnav.rules").read_text()
    assert 'ATTRS{idVendor}=="8086", ATTRS{idProduct}=="0b3a"' in rules  # D435i
    assert 'SUBSYSTEM=="tty"' in rules and 'GROUP="dialout"' in rules


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    prefix = tmp_path_factory.mktemp("root")
    site = sysconfig.get_paths()["purelib"]  # this environment's packages: no download
    proc = subprocess.run(
        ["bash", str(SYSTEMD / "install.sh"), "--prefix", str(prefix), "--deps-from", site],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return prefix, proc.stdout


def test_install_into_a_prefix(installed: tuple[Path, str]) -> None:
    prefix, out = installed
    for rel in (
        "etc/systemd/system/roomnav.service",
        "etc/systemd/network/80-can0.network",
        "etc/udev/rules.d/99-roomnav.rules",
        "etc/roomnav/roomnav.toml",
        "opt/roomnav/README.md",
    ):
        assert (prefix / rel).is_file(), rel
    assert (prefix / "etc/roomnav/roomnav.toml").stat().st_mode & 0o007 == 0  # not world-readable
    assert "skipped: user roomnav" in out and "skipped: enabling the unit" in out
    roomnav = prefix / "opt/roomnav/venv/bin/roomnav"
    check = subprocess.run(
        [str(roomnav), "config", "check", str(prefix / "etc/roomnav/roomnav.toml")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert check.returncode == 0 and check.stdout.strip().endswith(": OK"), check.stderr
    # The installed copy runs, not this checkout.
    where = subprocess.run(
        [
            str(prefix / "opt/roomnav/venv/bin/python"),
            "-c",
            "import app.service; print(app.service.__file__)",
        ],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=prefix,
    )
    assert str(prefix) in where.stdout, where.stdout + where.stderr


def test_install_again_keeps_the_robots_config(installed: tuple[Path, str]) -> None:
    prefix, _ = installed
    conf = prefix / "etc/roomnav/roomnav.toml"
    conf.write_text(conf.read_text() + "\n# edited on the robot\n")
    site = sysconfig.get_paths()["purelib"]
    proc = subprocess.run(
        ["bash", str(SYSTEMD / "install.sh"), "--prefix", str(prefix), "--deps-from", site],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0 and "kept the existing" in proc.stdout, proc.stderr
    assert conf.read_text().endswith("# edited on the robot\n")


def test_bad_options_are_one_line() -> None:
    proc = subprocess.run(
        ["bash", str(SYSTEMD / "install.sh"), "--frobnicate"], capture_output=True, text=True
    )
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "--frobnicate" in proc.stderr


@pytest.mark.skipif(
    shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed (Debian: systemd)"
)
def test_systemd_analyze_verify(installed: tuple[Path, str], tmp_path: Path) -> None:
    prefix, _ = installed
    # verify checks that ExecStart exists: point it at the binary installed in the prefix.
    unit = (prefix / "etc/systemd/system/roomnav.service").read_text()
    copy = tmp_path / "roomnav.service"
    copy.write_text(unit.replace("/opt/roomnav/", f"{prefix}/opt/roomnav/"))
    proc = subprocess.run(
        ["systemd-analyze", "verify", str(copy)], capture_output=True, text=True, timeout=60
    )
    # verify exits 0 on unknown keys and bad values: any line about our unit is a failure.
    complaints = [line for line in (proc.stdout + proc.stderr).splitlines() if "roomnav" in line]
    assert proc.returncode == 0 and not complaints, proc.stdout + proc.stderr
