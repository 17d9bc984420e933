from __future__ import annotations

import re
from pathlib import Path

import pytest

from app.config import Config, ConfigError, iter_keys, load_config

REPO = Path(__file__).resolve().parent.parent


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "roomnav.toml"
    p.write_text(text)
    return p


def test_defaults_without_a_file() -> None:
    cfg = load_config(None, environ={})
    assert cfg == Config()
    assert cfg.drive.left_node != cfg.drive.right_node


def test_a_full_file_is_read(tmp_path: Path) -> None:
    p = write(
        tmp_path,
        """
[log]
level = "debug"
[drive]
interface = "virtual"
channel = "test"
left_node = 5
right_node = 6
wheel_radius_m = 1
[lidar.fields]
protective_range_m = 0.6
""",
    )
    cfg = load_config(p, environ={})
    assert cfg.log.level == "debug"
    assert (cfg.drive.interface, cfg.drive.channel, cfg.drive.left_node) == ("virtual", "test", 5)
    assert isinstance(cfg.drive.wheel_radius_m, float) and cfg.drive.wheel_radius_m == 1.0
    assert cfg.lidar.fields.protective_range_m == 0.6


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ('[drive]\nchanel = "can1"', "drive.chanel"),
        ("[drvie]\nchannel = 1", "drvie"),
        ("[lidar.fields]\nwarning_rnge_m = 1.0", "lidar.fields.warning_rnge_m"),
        ('[drive]\nleft_node = "one"', "drive.left_node"),
        ("[drive]\nleft_node = 200", "drive.left_node"),
        ("[drive]\nleft_node = 2\nright_node = 2", "drive.right_node"),
        ("[camera]\nfps = 0", "camera.fps"),
        ("[camera]\ndepth = 1", "camera.depth"),
        ('[camera]\nbackend = "kinect"', "camera.backend"),
        ('[camera]\nbackend = "playback"', "camera.playback_file"),
        ("[lidar]\ntimeout_s = -1", "lidar.timeout_s"),
        ("[policy.avoidance]\nclearance_credit_per_m = -0.1", "policy.avoidance.clearance_credit_per_m"),
        ('log = "debug"', "log"),
    ],
)
def test_bad_keys_and_values_name_the_file_and_key(tmp_path: Path, text: str, key: str) -> None:
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_config(p, environ={})
    msg = str(err.value)
    assert str(p) in msg
    assert key in msg


def test_invalid_toml_and_missing_file_are_config_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(write(tmp_path, "[drive\n"), environ={})
    with pytest.raises(ConfigError, match="no such configuration file"):
        load_config(tmp_path / "absent.toml", environ={})


def test_environment_overrides_file(tmp_path: Path) -> None:
    p = write(tmp_path, '[drive]\nchannel = "can0"\n')
    cfg = load_config(p, environ={"ROOMNAV__DRIVE__CHANNEL": "can1", "ROOMNAV__DRIVE__LEFT_NODE": "9"})
    assert cfg.drive.channel == "can1" and cfg.drive.left_node == 9
    with pytest.raises(ConfigError, match=r"drive\.bogus"):
        load_config(p, environ={"ROOMNAV__DRIVE__BOGUS": "1"})


def test_docs_list_every_key() -> None:
    from app.config import markdown_reference

    doc = (REPO / "docs" / "config.md").read_text()
    assert markdown_reference() in doc, "docs/config.md is stale: regenerate with `roomnav config docs`"
    documented = set(re.findall(r"^\| `([a-z0-9_.]+)` \|", doc, flags=re.M))
    keys = {k for k, _, _ in iter_keys()}
    assert keys == documented, f"undocumented: {keys - documented}, stale: {documented - keys}"


def test_cli_rejects_a_bad_key_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from app.cli import main

    p = write(tmp_path, '[drive]\nchanel = "x"\n')
    assert main(["config", "check", str(p)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "drive.chanel" in err[0] and str(p) in err[0]


def test_the_robots_example_config_is_valid() -> None:
    cfg = load_config(REPO / "systemd" / "roomnav.toml", environ={})
    assert (cfg.drive.interface, cfg.drive.channel, cfg.lidar.backend) == ("socketcan", "can0", "s300")
