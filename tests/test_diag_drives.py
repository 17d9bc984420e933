"""`roomnav diag drives`: passes against emulated drives, fails naming the drive when one faults,
raises HalOpenError on a bus that cannot be opened; the wire-latency pairing on its own."""

from __future__ import annotations

import can
import pytest

from app.cli import main
from app.config import Config, config_from_dict
from app.diag import Check, Verdict, failed
from app.diag.drives import echo_latencies, run
from hal.types import HalOpenError

DURATION_S = 0.5  # ten event-timer TPDOs per drive: enough for a stable rate


def by_name(checks: list[Check]) -> dict[str, Check]:
    return {c.name: c for c in checks}


def test_simulated_drives_pass() -> None:
    checks = run(Config(), simulate=True, playback=None, duration_s=DURATION_S)
    assert not failed(checks), [c for c in checks if c.verdict is not Verdict.PASS]
    names = by_name(checks)
    for side in ("left", "right"):
        for what in ("nmt state", "cia402 state", "fault", "voltage", "feedback rate", "heartbeat age"):
            assert names[f"{side} {what}"].verdict is Verdict.PASS
        assert names[f"{side} command latency"].value.endswith(" ms")
        assert names[f"{side} velocity latency"].value.endswith(" ms")
    assert names["enable"].value.endswith(" ms")
    assert all(c.device == "drives" for c in checks)


@pytest.mark.parametrize(
    ("inject", "detail"), [("overcurrent", "0x2310"), ("undervoltage", "0x3220"), ("silent", "silent")]
)
def test_a_fault_fails_the_fault_check_of_that_drive(inject: str, detail: str) -> None:
    # Long enough for the feedback time-out (0.25 s) to expire with margin on a busy machine.
    checks = run(
        Config(), simulate=True, playback=None, duration_s=0.6 if inject == "silent" else 0.3, inject=inject
    )
    assert failed(checks)
    names = by_name(checks)
    assert names["left fault"].verdict is Verdict.FAIL
    assert detail in names["left fault"].detail or detail in names["left fault"].value
    assert names["right fault"].verdict is Verdict.PASS


def test_unopenable_bus_raises_open_error() -> None:
    cfg = config_from_dict({"drive": {"interface": "socketcan", "channel": "can9"}})
    with pytest.raises(HalOpenError, match="can9"):
        run(cfg, simulate=False, playback=None, duration_s=DURATION_S)


def test_cli_exit_codes(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["diag", "drives", "--simulate", "--duration", str(DURATION_S)]) == 0
    assert "left fault" in capsys.readouterr().out


def _frame(t: float, cob_id: int, word: int, value: int) -> can.Message:
    data = word.to_bytes(2, "little") + value.to_bytes(4, "little", signed=True)
    return can.Message(timestamp=t, arbitration_id=cob_id, data=data, is_extended_id=False)


def test_echo_pairing_uses_the_frame_timestamps() -> None:
    frames = [
        _frame(0.000, 0x201, 0x02, 0),
        _frame(0.001, 0x181, 0x0250, 0),  # switch on disabled
        _frame(0.010, 0x201, 0x06, 0),  # shutdown
        _frame(0.011, 0x181, 0x0250, 0),  # not yet
        _frame(0.013, 0x181, 0x0231, 0),  # ready to switch on: 3 ms
        _frame(0.020, 0x201, 0x06, 500),  # new target
        _frame(0.0205, 0x181, 0x0231, 12),  # velocity moved: 0.5 ms
        _frame(0.030, 0x182, 0x0237, 0),  # the other drive: ignored
        _frame(0.040, 0x201, 0x07, 500),  # switch on, never echoed within the window
        _frame(0.500, 0x181, 0x0233, 500),
    ]
    echo = echo_latencies(frames, 1)
    assert echo.state_ms == pytest.approx([3.0])
    assert echo.velocity_ms == pytest.approx([0.5])
    assert len(echo.tpdo_times) == 5
