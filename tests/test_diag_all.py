"""`roomnav diag all`: passes against the emulators, fails naming the right check when a fault is
injected in each emulator; the CAN link checks from `ip` JSON; a damaged model; the support bundle."""

from __future__ import annotations

import json
import shutil
import tarfile
from pathlib import Path

import pytest

from app.cli import main
from app.config import config_from_dict
from app.demo import demo_map_dir
from app.diag import Check, Verdict
from app.diag.can import can_link_checks
from app.diag.full import injections, run_all
from app.diag.model import run as model_run

DURATION_S = 0.6  # the drives' feedback time-out (0.25 s) expires within it with margin


def failing(checks: list[Check]) -> list[Check]:
    return [c for c in checks if c.verdict is Verdict.FAIL]


def test_all_simulated_passes(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["diag", "all", "--simulate", "--json", "--duration", str(DURATION_S)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["ok"] is True
    devices = {c["device"] for c in doc["checks"]}
    assert devices == {"camera", "can", "lidar", "drives", "model", "map", "system"}
    names = {(c["device"], c["check"]) for c in doc["checks"]}
    for want in [
        ("drives", "left nmt state"),
        ("drives", "right cia402 state"),
        ("drives", "left fault"),
        ("drives", "left feedback rate"),
        ("lidar", "crc errors"),
        ("lidar", "telegram rate"),
        ("camera", "fps"),
        ("camera", "intrinsics"),
        ("model", "loads"),
        ("model", "input size"),
        ("model", "inference time"),
        ("map", "classes match"),
        ("system", "disk space"),
        ("system", "clock agreement"),
    ]:
        assert want in names, want


@pytest.mark.parametrize(
    ("inject", "device", "check"),
    [
        ("bitflips", "lidar", "crc errors"),
        ("overcurrent", "drives", "left fault"),
        ("dropout", "camera", "frames"),
    ],
)
def test_an_injected_fault_fails_the_right_check(inject: str, device: str, check: str) -> None:
    assert injections()[inject] == device
    checks = run_all(config_from_dict({}), simulate=True, duration_s=DURATION_S, inject=inject)
    bad = failing(checks)
    assert bad and {c.device for c in bad} == {device}, [c.as_dict() for c in bad]
    assert check in {c.name for c in bad}


def test_bad_inject_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["diag", "all", "--simulate", "--inject", "meltdown"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bitflips" in err[0] and "dropout" in err[0]


def can_link(state: str, tx: int = 0, rx: int = 0, up: bool = True, bus_off: int = 0) -> dict:
    return {
        "ifname": "can0",
        "flags": ["NOARP", "UP", "LOWER_UP"] if up else ["NOARP"],
        "operstate": "UP" if up else "DOWN",
        "linkinfo": {
            "info_kind": "can",
            "info_data": {
                "state": state,
                "berr_counter": {"tx": tx, "rx": rx},
                "bittiming": {"bitrate": 500000},
            },
            "info_xstats": {"restarts": bus_off, "bus_off": bus_off},
        },
        "stats64": {"rx": {"errors": 0}},
    }


def test_can_link_checks() -> None:
    ok = {c.name: c for c in can_link_checks(can_link("ERROR-ACTIVE"), "can0")}
    assert all(c.verdict is Verdict.PASS for c in ok.values()) and ok["error counters"].value == "tx 0 rx 0"
    passive = {c.name: c for c in can_link_checks(can_link("ERROR-PASSIVE", tx=130, bus_off=2), "can0")}
    assert passive["bus state"].verdict is Verdict.FAIL and passive["error counters"].verdict is Verdict.FAIL
    assert passive["bus-off"].verdict is Verdict.WARN
    down = {c.name: c for c in can_link_checks(can_link("STOPPED", up=False), "can0")}
    assert down["link"].verdict is Verdict.FAIL and down["bus state"].verdict is Verdict.FAIL


def test_a_damaged_model_fails_loads(tmp_path: Path) -> None:
    site = tmp_path / "map"
    shutil.copytree(demo_map_dir(), site)
    head = site / "roomnet" / "head.onnx"
    head.write_bytes(head.read_bytes()[:-100] + bytes(100))
    checks = model_run(config_from_dict({"service": {"map_dir": str(site)}}), simulate=False)
    named = {(c.device, c.name): c for c in checks}
    assert named[("map", "valid")].verdict is Verdict.PASS
    assert (
        named[("model", "loads")].verdict is Verdict.FAIL and "head.onnx" in named[("model", "loads")].detail
    )


def test_record_bundle(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = tmp_path / "roomnav.toml"
    config.write_text(f'[service]\ncontrol_socket = "{tmp_path / "none.sock"}"\n')
    log = tmp_path / "roomnav.log"
    log.write_text("".join(f"line {i}\n" for i in range(1000)))
    out = tmp_path / "out" / "bundle.tar.gz"
    args = [
        "diag",
        "record-bundle",
        "--simulate",
        "--config",
        str(config),
        "--log",
        str(log),
        "--out",
        str(out),
    ]
    assert main(args) == 0
    assert "not included: status.json" in capsys.readouterr().out  # no service is running
    with tarfile.open(out) as tar:
        names = set(tar.getnames())

        def read(n: str) -> bytes:
            member = tar.extractfile(f"roomnav-bundle/{n}")
            assert member is not None, n  # a regular file, not a directory
            return member.read()

        for n in (
            "config.toml",
            "config.json",
            "versions.json",
            "log.txt",
            "scan.json",
            "manifest.json",
            "frames/frame-0.png",
            "frames/frame-2.png",
        ):
            assert f"roomnav-bundle/{n}" in names, n
        assert read("config.toml") == config.read_bytes()
        assert read("log.txt").decode().splitlines()[-1] == "line 999"
        assert len(json.loads(read("scan.json"))["ranges_m"]) == 541
        assert read("frames/frame-0.png")[:4] == b"\x89PNG"
        assert "status.json" in json.loads(read("manifest.json"))["missing"]
    assert not out.with_name(out.name + ".part").exists()
