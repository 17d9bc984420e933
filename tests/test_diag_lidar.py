"""`roomnav diag lidar`: passes against the emulator, fails by name when the link is bad."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from app.config import Config, config_from_dict
from app.diag import Verdict, failed
from app.diag.lidar import _status_check, demo_scene_ranges, run
from hal.config import ScannerFieldConfig
from hal.sick_s300 import BEAMS, beam_angles
from hal.sim.s300_emulator import Corruption, field_flags
from hal.types import HalOpenError, Scan

DURATION_S = 0.5


def by_name(checks: list) -> dict:
    return {c.name: c for c in checks}


def test_simulated_scanner_passes() -> None:
    checks = run(Config(), simulate=True, playback=None, duration_s=DURATION_S)
    named = by_name(checks)
    assert not failed(checks), [c.as_dict() for c in checks if c.verdict is Verdict.FAIL]
    assert all(c.device == "lidar" for c in checks)
    for name in ("port opens", "crc errors", "framing errors", "bytes skipped", "scanner status",
                 "beams per scan", "lost scans"):  # fmt: skip
        assert named[name].verdict is Verdict.PASS, named[name]
    # Timing checks measure this machine too: a loaded CI runner may WARN, but never FAIL them here.
    for name in ("telegram rate", "scan age", "scan interval", "latency"):
        assert named[name].verdict is not Verdict.FAIL, named[name]
    assert named["beams per scan"].value == "541"
    assert named["crc errors"].value == "0.0%"
    hz = float(named["telegram rate"].value.split()[0])
    assert 15.0 <= hz <= 35.0
    # The demo scene has a box in the warning field and nothing in the protective field.
    assert named["warning field"].verdict is Verdict.WARN
    assert named["protective field"].verdict is Verdict.PASS


def test_bit_flips_fail_the_crc_check() -> None:
    checks = run(
        Config(),
        simulate=True,
        playback=None,
        duration_s=DURATION_S,
        corruption=Corruption(bit_error_rate=2e-3),
    )
    named = by_name(checks)
    assert named["crc errors"].verdict is Verdict.FAIL
    assert float(named["crc errors"].value.rstrip("%")) > 50
    assert named["telegram rate"].verdict is Verdict.FAIL
    assert failed(checks)


def test_missing_port_raises() -> None:
    cfg = config_from_dict({"lidar": {"port": "/dev/ttyUSB-roomnav-missing"}})
    with pytest.raises(HalOpenError, match="ttyUSB-roomnav-missing"):
        run(cfg, simulate=False, playback=None, duration_s=DURATION_S)


def test_cli_missing_port_is_one_line_and_exit_1(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "roomnav.toml"
    cfg.write_text('[lidar]\nport = "/dev/ttyUSB-roomnav-missing"\n')
    assert main(["diag", "lidar", "--config", str(cfg), "--duration", "0.1"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "HalOpenError" in err and "/dev/ttyUSB-roomnav-missing" in err


def test_demo_scene_respects_the_configured_fields() -> None:
    fields = ScannerFieldConfig(protective_range_m=1.0, warning_range_m=2.0, warning_half_width_m=1.0)
    protective, warning = field_flags(beam_angles(), demo_scene_ranges(fields), fields)
    assert warning.any() and not protective.any()


def test_bad_status_fails() -> None:
    def scan(status: int) -> Scan:
        z = np.zeros(BEAMS, bool)
        return Scan(1, 0.0, beam_angles(), np.ones(BEAMS), z, z, z, status=status)

    assert _status_check([scan(0), scan(0)]).verdict is Verdict.PASS
    check = _status_check([scan(0), scan(0x0100)])
    assert check.verdict is Verdict.FAIL and check.value == "0x0100"
