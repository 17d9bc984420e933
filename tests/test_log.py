from __future__ import annotations

import io
import json
import logging

import structlog

from app.log import get_logger, setup_logging


def test_json_lines_off_a_terminal_include_stdlib_records() -> None:
    out = io.StringIO()  # not a tty -> JSON
    setup_logging("info", "auto", stream=out)
    get_logger("roomnav.test").info("drive_enabled", node=3)
    logging.getLogger("canopen.test").warning("sdo %s", "abort")
    lines = [json.loads(x) for x in out.getvalue().splitlines()]
    assert lines[0]["event"] == "drive_enabled" and lines[0]["node"] == 3 and lines[0]["level"] == "info"
    assert lines[1]["event"] == "sdo abort" and lines[1]["logger"] == "canopen.test"
    assert all("timestamp" in x for x in lines)


def test_console_format_and_levels() -> None:
    out = io.StringIO()
    setup_logging("warning", "console", stream=out)
    get_logger("x").info("hidden")
    get_logger("x").error("shown", reason="test")
    text = out.getvalue()
    assert "hidden" not in text and "shown" in text and "reason" in text
    assert not text.lstrip().startswith("{")


def test_capture_logs_works_for_tests() -> None:
    setup_logging("info", "json", stream=io.StringIO())
    with structlog.testing.capture_logs() as logs:
        get_logger("x").info("event_a", k=1)
    assert logs == [{"event": "event_a", "k": 1, "log_level": "info"}]
