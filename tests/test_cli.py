"""The command line as a technician meets it: one clear line and a non-zero exit on bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from app.cli import main

REPO = Path(__file__).resolve().parent.parent


def run_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    """The installed entry point in a child process, as a user runs it (no traceback may leak)."""
    return subprocess.run(
        [sys.executable, "-m", "app.cli", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def one_error_line(proc: subprocess.CompletedProcess[str]) -> str:
    assert proc.returncode != 0, proc.stdout
    assert "Traceback" not in proc.stderr, proc.stderr
    lines = [x for x in proc.stderr.splitlines() if x.startswith("roomnav:")]
    assert len(lines) == 1, proc.stderr
    return lines[0]


def write_config(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "roomnav.toml"
    p.write_text(text)
    return p


def test_missing_serial_port(tmp_path: Path) -> None:
    cfg = write_config(tmp_path, '[lidar]\nport = "/dev/ttyNOSUCHPORT"\n')
    line = one_error_line(run_cli("diag", "lidar", "--config", str(cfg)))
    assert "/dev/ttyNOSUCHPORT" in line


def test_missing_can_channel(tmp_path: Path) -> None:
    cfg = write_config(tmp_path, '[drive]\ninterface = "socketcan"\nchannel = "can9"\n')
    line = one_error_line(run_cli("diag", "drives", "--config", str(cfg)))
    assert "can9" in line


def test_corrupt_eds(tmp_path: Path) -> None:
    eds = tmp_path / "broken.eds"
    eds.write_bytes(b"[FileInfo]\nthis is = not\n\x00\xff[1000\n")
    cfg = write_config(tmp_path, f'[drive]\ninterface = "virtual"\nchannel = "x"\neds = "{eds}"\n')
    line = one_error_line(run_cli("diag", "drives", "--simulate", "--config", str(cfg)))
    assert "broken.eds" in line


def test_missing_camera() -> None:
    line = one_error_line(run_cli("diag", "camera"))
    assert "RealSense" in line or "camera" in line


def test_truncated_telegrams_fail_a_named_check() -> None:
    proc = run_cli("diag", "lidar", "--simulate", "--inject", "truncate", "--duration", "1", "--json")
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    report = json.loads(proc.stdout)
    failed = {c["check"] for c in report["checks"] if c["verdict"] == "FAIL"}
    assert "framing errors" in failed


def test_inject_needs_simulate(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["diag", "drives", "--inject", "overcurrent"]) == 2
    assert "--simulate" in capsys.readouterr().err


def test_bench_hal_prints_throughput_and_round_trip() -> None:
    proc = run_cli("bench", "hal", "--quick")
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "s300 parse" in out and "telegrams/s" in out and "can velocity round trip" in out
    parse = next(line for line in out.splitlines() if line.startswith("s300 parse, one buffer"))
    assert float(parse.split()[4]) > 0.0  # a number, not a timing claim: benchmarks are not tests


def test_hal_demo_runs_to_ok(tmp_path: Path) -> None:
    proc = run_cli("demo", "--hardware", "--duration", "2", "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads((tmp_path / "hal-demo.json").read_text())
    assert summary["ok"] and summary["recovered"] and "0x2310" in summary["fault_reported"]


def test_bench_sim_prints_closed_loop_steps_and_render_times() -> None:
    proc = run_cli("bench", "sim", "--quick")
    assert proc.returncode == 0, proc.stderr
    for name in ("closed-loop step", "render 320x240", "render 640x480", "ray cast 541 beams"):
        assert name in proc.stdout
