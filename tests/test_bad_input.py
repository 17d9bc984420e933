"""Bad input (issue #8): properties of the four parsers that take outside input, a regression test
for each bug the fuzzer found in them, and a seeded smoke run of the fuzz harness (app.fuzz).

Every property: any input ends as a result or as the documented refusal (the S300 parser counts
and skips; parse_request raises ProtocolError; load_map MapError; load_config ConfigError), with
a message that names the file; never another exception."""

from __future__ import annotations

import json
import math
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import app.fuzz as fuzz
from app.cli import main
from app.config import Config, ConfigError, config_from_dict, iter_keys, load_config
from app.control import OP_FIELDS, ProtocolError, Request, parse_request
from app.fuzz import (
    PROTOCOL_CODES,
    ControlTarget,
    FuzzInput,
    MapTarget,
    Raw,
    Target,
    dump_json,
    dump_toml,
    mini_map,
    run_fuzz,
    run_one,
    run_range,
)
from app.topomap import MAP_FILE, MapError, TopoMap, load_map
from hal.sick_s300 import (
    BEAMS,
    MAX_RANGE_M,
    MAX_TELEGRAM_BYTES,
    PROTOCOL_1_02,
    S300Parser,
    SizeRule,
    beam_angles,
    crc16_ccitt_false,
    encode_telegram,
)

# Deterministic: the same examples every run (no database, no random seed), no per-example deadline
# on a shared 2-core machine.
PROPS = settings(
    derandomize=True,
    database=None,
    deadline=None,
    max_examples=120,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
FEW = settings(PROPS, max_examples=40)

# ------------------------------------------------------------------------------------ S300


def _telegrams() -> list[bytes]:
    rng = np.random.default_rng(5)
    return [
        encode_telegram(rng.integers(0, 8192, BEAMS) / 100.0, scan_number=1),
        encode_telegram(np.full(BEAMS, 1.5), protective=np.ones(BEAMS), scan_number=2, status=0x0100),
        encode_telegram(rng.integers(0, 8192, BEAMS) / 100.0, scan_number=3, protocol_version=PROTOCOL_1_02),
        encode_telegram(np.full(BEAMS, 80.0), scan_number=4, rule=SizeRule.PROTOCOL_1_03_NO_FIELDS),
    ]


TELEGRAMS = _telegrams()


def _feed(parser: S300Parser, data: bytes, cuts: list[int]) -> list[Any]:
    scans = []
    pos = 0
    for i, cut in enumerate(sorted(cuts)):
        scans += parser.feed(data[pos:cut], float(i))
        pos = max(pos, cut)
        assert parser.buffered <= MAX_TELEGRAM_BYTES
    return scans + parser.feed(data[pos:], 99.0)


def _check_scans(parser: S300Parser, data: bytes, scans: list[Any], beams: int | None) -> None:
    st_ = parser.stats
    assert st_.bytes_in == len(data) == st_.bytes_parsed + st_.bytes_skipped + parser.buffered
    for s in scans:
        n = s.ranges.shape[0]
        assert beams is None or n == beams
        assert s.angles.shape == s.protective.shape == s.warning.shape == s.reflector.shape == (n,)
        assert np.array_equal(s.angles, beam_angles(n))
        assert np.all((s.ranges >= 0) & (s.ranges <= MAX_RANGE_M))


def _key(s: Any) -> tuple[Any, ...]:
    return s.scan_number, s.status, s.ranges.tobytes(), s.protective.tobytes(), s.warning.tobytes()


@PROPS
@given(st.binary(max_size=3000), st.lists(st.integers(0, 3000), max_size=16), st.booleans())
def test_s300_any_bytes_in_any_chunking_give_valid_scans_or_counted_errors(
    data: bytes, cuts: list[int], any_device: bool
) -> None:
    parser = S300Parser(address=None, expected_beams=None) if any_device else S300Parser()
    scans = _feed(parser, data, cuts)  # never raises
    _check_scans(parser, data, scans, None if any_device else BEAMS)


EDITS = st.lists(st.tuples(st.integers(0, 1107), st.integers(0, 255)), min_size=1, max_size=6)


@PROPS
@given(
    st.lists(st.sampled_from(range(len(TELEGRAMS))), min_size=1, max_size=3),
    EDITS,
    st.booleans(),
    st.binary(max_size=40),
    st.lists(st.integers(0, 4000), max_size=12),
)
def test_s300_mutated_telegrams_are_scans_or_counted_and_chunking_does_not_matter(
    which: list[int], edits: list[tuple[int, int]], fix_crc: bool, garbage: bytes, cuts: list[int]
) -> None:
    """Header fields and words set to any value (the CRC made to match or not): the parser gives
    valid scans or counts the telegram, and how the stream is cut changes nothing."""
    first = bytearray(TELEGRAMS[which[0]])
    for pos, value in edits:
        first[pos] = value
    if fix_crc:
        first[-2:] = crc16_ccitt_false(first, 4, len(first) - 2).to_bytes(2, "little")
    data = garbage + bytes(first) + b"".join(TELEGRAMS[i] for i in which[1:])
    parser = S300Parser()
    scans = _feed(parser, data, cuts)
    _check_scans(parser, data, scans, BEAMS)
    assert [_key(s) for s in scans] == [_key(s) for s in S300Parser().feed(data, 0.0)]
    assert len(scans) >= len(which) - 1  # the untouched telegrams after the edited one all come out


# --------------------------------------------------------------------------- control protocol


def _refusal_is_clear(line: bytes) -> Request | None:
    try:
        return parse_request(line, max_bytes=4096)
    except ProtocolError as exc:
        assert exc.code in PROTOCOL_CODES and str(exc).strip(), (exc.code, str(exc))
        return None


@PROPS
@given(st.binary(max_size=600))
def test_parse_request_on_any_bytes_is_a_request_or_a_protocol_error(line: bytes) -> None:
    _refusal_is_clear(line)


JSON_SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=80),
)
JSON_VALUES = st.recursive(
    JSON_SCALARS,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=10), inner, max_size=4),
    max_leaves=12,
)
REQUEST_FIELDS = st.sampled_from(["v", "op", "id", "image_id", "image_b64", "x"])


@PROPS
@given(
    st.dictionaries(REQUEST_FIELDS, JSON_VALUES | st.sampled_from([1, "status", "goal", "cancel", "img-1"]))
)
def test_parse_request_on_any_json_object_is_a_request_or_a_protocol_error(doc: dict[str, Any]) -> None:
    request = _refusal_is_clear(dump_json(doc).encode())
    if request is not None:
        assert request.op in OP_FIELDS and doc["v"] == 1 and doc["op"] == request.op


@PROPS
@given(
    st.sampled_from(sorted(OP_FIELDS)),
    st.one_of(st.none(), st.integers(-(2**52), 2**52), st.text(max_size=64)),
    st.from_regex(r"[A-Za-z0-9][A-Za-z0-9._-]{0,40}", fullmatch=True),
)
def test_every_valid_request_parses_to_what_it_says(op: str, rid: str | int | None, image_id: str) -> None:
    doc: dict[str, Any] = {"v": 1, "op": op}
    if rid is not None:
        doc["id"] = rid
    if op == "goal":
        doc["image_id"] = image_id
    request = parse_request(json.dumps(doc).encode() + b"\r\n")
    assert request == Request(op, rid, image_id=image_id if op == "goal" else None)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def control_target(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ControlTarget]:
    target = ControlTarget(tmp_path_factory.mktemp("control"))
    yield target
    target.close()


@FEW
@given(st.lists(st.binary(max_size=200), min_size=1, max_size=4), st.booleans())
def test_the_socket_server_answers_every_line_with_a_valid_reply(
    control_target: ControlTarget, lines: list[bytes], newline: bool
) -> None:
    payload = b"\n".join(lines) + (b"\n" if newline else b"")
    try:
        assert control_target.execute(FuzzInput(payload, {"server": True})) in ("accepted", "rejected")
    finally:
        control_target.close()  # its threads may not outlive the example (the leaked-thread guard)


# ------------------------------------------------------------------------------------- config

KEYS = [key for key, _type, _default in iter_keys()]
SECTIONS = sorted({k.split(".")[0] for k in KEYS})
LEAVES = sorted({k.split(".")[-1] for k in KEYS})
TOML_SCALARS = st.one_of(
    st.booleans(),
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=30),
    st.dates(),
)
TOML_VALUES = st.recursive(
    TOML_SCALARS,
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.sampled_from(LEAVES), inner, max_size=3),
    max_leaves=8,
)
TABLES = st.dictionaries(
    st.sampled_from(SECTIONS) | st.text(min_size=1, max_size=8),
    st.dictionaries(st.sampled_from(LEAVES) | st.text(min_size=1, max_size=8), TOML_VALUES, max_size=6)
    | TOML_SCALARS,
    max_size=4,
)


def _finite_everywhere(cfg: Config) -> bool:
    return fuzz._non_finite(cfg) is None


@PROPS
@given(TABLES)
def test_config_from_any_toml_able_dict_is_a_config_or_a_config_error(table: dict[str, Any]) -> None:
    try:
        cfg = config_from_dict(table, "site.toml")
    except ConfigError as exc:
        assert str(exc).startswith("site.toml: ")
        return
    assert _finite_everywhere(cfg)


@PROPS
@given(TABLES, st.binary(max_size=40), st.integers(0, 2000))
def test_load_config_on_any_file_names_the_file(
    tmp_path_factory: pytest.TempPathFactory, table: dict[str, Any], junk: bytes, at: int
) -> None:
    path = tmp_path_factory.getbasetemp() / "bad-input.toml"
    text = dump_toml(table).encode()
    path.write_bytes(text[:at] + junk + text[at:] if junk else text)
    try:
        cfg = load_config(path, environ={})
    except ConfigError as exc:
        assert str(path) in str(exc)
        return
    assert _finite_everywhere(cfg)


ENV_NAMES = st.sampled_from(
    ["ROOMNAV__" + "__".join(k.upper().split(".")) for k in KEYS[:40]]
    + ["ROOMNAV__DRIVE", "ROOMNAV__LIDAR__FIELDS", "ROOMNAV__", "ROOMNAV____X", "ROOMNAV__LOG__LEVEL__X"]
) | st.text(max_size=12).map(lambda s: "ROOMNAV__" + s)


@PROPS
@given(st.dictionaries(ENV_NAMES, st.text(max_size=30).map(lambda s: s.replace("\0", "")), max_size=5))
def test_any_roomnav_environment_is_a_config_or_a_config_error(environ: dict[str, str]) -> None:
    try:
        cfg = load_config(None, environ=environ)
    except ConfigError as exc:
        assert str(exc).strip()
        return
    assert _finite_everywhere(cfg)


# ---------------------------------------------------------------------------------------- map


@pytest.fixture(scope="module")
def small_map(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The demo map with 8x6 images: the shipped map.json, fast to load."""
    return mini_map(tmp_path_factory.mktemp("map"))


def _load_mutated(root: Path, text: bytes) -> TopoMap | None:
    original = (root / MAP_FILE).read_bytes()
    (root / MAP_FILE).write_bytes(text)
    try:
        return load_map(root)
    except MapError as exc:
        assert str(root) in str(exc), str(exc)
        return None
    finally:
        (root / MAP_FILE).write_bytes(original)


@FEW
@given(st.data(), JSON_VALUES | st.sampled_from(["img-0001", "dock", "x" * 300, 10**400, -1, math.nan]))
def test_load_map_on_map_json_with_any_value_anywhere(
    small_map: Path, data: st.DataObject, value: Any
) -> None:
    """One node of the real map.json, chosen anywhere, replaced by any JSON value."""
    doc: Any = json.loads((small_map / MAP_FILE).read_text())
    node, path = doc, []
    while isinstance(node, dict | list) and node and data.draw(st.booleans()):
        key = data.draw(st.sampled_from(list(node) if isinstance(node, dict) else list(range(len(node)))))
        path.append(key)
        node = node[key]
    if not path:
        doc = value
    else:
        parent = doc
        for key in path[:-1]:
            parent = parent[key]
        parent[path[-1]] = value
    _load_mutated(small_map, dump_json(doc).encode())


@FEW
@given(st.integers(0, 40000), st.integers(0, 64), st.binary(max_size=64))
def test_load_map_on_map_json_with_bytes_replaced(small_map: Path, at: int, cut: int, junk: bytes) -> None:
    text = (small_map / MAP_FILE).read_bytes()
    _load_mutated(small_map, text[:at] + junk + text[at + cut :])


# ------------------------------------------------------------------ regressions: bugs found


def _map_with(root: Path, edit: Any) -> Path:
    doc = json.loads((root / MAP_FILE).read_text())
    edit(doc)
    (root / MAP_FILE).write_text(dump_json(doc))
    return root


@pytest.fixture()
def map_copy(small_map: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(small_map, tmp_path / "map"))


@pytest.mark.parametrize(
    "text",
    [
        '{"format": ' + "[" * 100_000 + "]" * 100_000 + "}",  # RecursionError from json
        '{"format": ' + '{"a": ' * 100_000 + "1" + "}" * 100_001,
        '{"format": "roomnav-map", "schema_version": ' + "1" * 5000 + "}",  # ValueError: int()'s digit limit
    ],
    ids=["nested-arrays", "nested-objects", "5000-digits"],
)
def test_map_json_too_deep_or_too_long_a_number_is_a_map_error(map_copy: Path, text: str) -> None:
    (map_copy / MAP_FILE).write_text(text)
    with pytest.raises(MapError, match=r"map\.json: bad JSON: "):
        load_map(map_copy)


def _set_fx(doc: Any) -> None:
    doc["camera"]["fx"] = Raw("1" + "0" * 400)


def _set_centroid(doc: Any) -> None:
    doc["rooms"][0]["stats"]["centroid"] = [Raw("1" + "0" * 400), 1.0]


def _set_crossing_cost(doc: Any) -> None:
    doc["edges"][0]["crossing_costs_s"] = [1.0, Raw("-" + "9" * 400)]


def _set_nan_centroid(doc: Any) -> None:
    doc["rooms"][0]["stats"]["centroid"] = [math.nan, 0.0]


@pytest.mark.parametrize(
    ("edit", "key"),
    [
        (_set_fx, "camera.fx"),
        (_set_centroid, "rooms[0].stats.centroid"),
        (_set_crossing_cost, "edges[0].crossing_costs_s[1]"),
        (_set_nan_centroid, "rooms[0].stats.centroid"),
    ],
    ids=["camera", "centroid", "crossing-cost", "nan-centroid"],
)
def test_map_numbers_beyond_a_float_are_a_map_error(map_copy: Path, edit: Any, key: str) -> None:
    """An int of 400 digits made math.isfinite (and float) raise OverflowError."""
    with pytest.raises(MapError, match=key.replace("[", r"\[").replace("]", r"\]")):
        load_map(_map_with(map_copy, edit))


def test_an_image_id_too_long_for_a_file_name_is_a_map_error(map_copy: Path) -> None:
    """A 300-character id is a valid id, but no file can have its name: Path.is_file raised OSError."""
    long_id = "a" * 300
    text = (map_copy / MAP_FILE).read_text().replace("img-0003", long_id)
    (map_copy / MAP_FILE).write_text(text)
    with pytest.raises(MapError, match=f"images/{long_id}.png: cannot read: File name too long"):
        load_map(map_copy)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("a = " + "[" * 100_000 + "]" * 100_000, "arrays or inline tables nested too deeply"),
        ("a = " + "{b = " * 10_000 + "1" + "}" * 10_000, "arrays or inline tables nested too deeply"),
        ("[log]\nlevel = " + "1" * 5000, "not valid TOML: Exceeds the limit"),
        ("[log]\nlevel." + ".".join(["a"] * 2000) + " = 1", "tables nested too deeply"),  # in repr()
    ],
    ids=["arrays", "inline-tables", "5000-digits", "dotted-key"],
)
def test_config_too_deep_or_too_long_a_number_is_a_config_error(
    tmp_path: Path, text: str, match: str
) -> None:
    path = tmp_path / "roomnav.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=match) as err:
        load_config(path, environ={})
    assert str(path) in str(err.value)


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("[safety]\nside_margin_m = nan", "safety.side_margin_m"),  # nan < 0 is false: it passed
        ("[service]\nrequest_timeout_s = inf", "service.request_timeout_s"),
        ("[policy]\nreach_min_peak = -inf", "policy.reach_min_peak"),
        ("[lidar.fields]\nwarning_range_m = " + "1" * 400, "lidar.fields.warning_range_m"),  # OverflowError
    ],
)
def test_config_numbers_must_be_finite(tmp_path: Path, text: str, key: str) -> None:
    path = tmp_path / "roomnav.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=f"{key}: expected a finite number"):
        load_config(path, environ={})


@pytest.mark.parametrize(
    "environ",
    [
        {"ROOMNAV__DRIVE": "1", "ROOMNAV__DRIVE__CHANNEL": "can1"},  # TypeError: int item assignment
        {"ROOMNAV__DRIVE__CHANNEL": "can1", "ROOMNAV__DRIVE": "1"},  # (silently replaced the table)
        {"ROOMNAV__LIDAR__FIELDS": "x", "ROOMNAV__LIDAR__FIELDS__WARNING_RANGE_M": "2"},  # AttributeError
    ],
)
def test_environment_value_and_table_at_one_key_is_a_config_error(environ: dict[str, str]) -> None:
    with pytest.raises(
        ConfigError, match=r"environment: ROOMNAV__.* and another variable both set ROOMNAV__"
    ):
        load_config(None, environ=environ)


def test_environment_values_too_deep_or_too_long_are_strings() -> None:
    """tomllib's RecursionError and ValueError escaped; such a value is a bare word, as documented."""
    cfg = load_config(None, environ={"ROOMNAV__DRIVE__CHANNEL": "[" * 5000})
    assert cfg.drive.channel == "[" * 5000
    with pytest.raises(ConfigError, match=r"drive\.left_node: expected an integer"):
        load_config(None, environ={"ROOMNAV__DRIVE__LEFT_NODE": "1" * 5000})


def test_file_and_environment_tables_both_thousands_deep_are_a_config_error(tmp_path: Path) -> None:
    path = tmp_path / "roomnav.toml"
    path.write_text("[log]\n" + ".".join(["a"] * 1500) + " = 1\n")
    environ = {"ROOMNAV__LOG__" + "__".join(["A"] * 1500): "2"}
    with pytest.raises(ConfigError, match="tables nested too deeply"):
        load_config(path, environ=environ)


# ------------------------------------------------------------------------- the harness itself


def test_fuzz_smoke_finds_nothing_and_is_deterministic(tmp_path: Path) -> None:
    counts = {"s300": 1000, "control": 1000, "config": 150, "map": 100}  # the last two are slow
    t0 = time.perf_counter()
    results = run_fuzz(counts, seed=3, out_dir=tmp_path)
    failures = {name: r.signatures for name, r in results.items() if r.crashes or r.hangs}
    assert not failures, failures
    for name, r in results.items():
        assert r.inputs == counts[name] == r.accepted + r.rejected
        assert r.accepted > 0 and r.rejected > 0  # the corpus is valid and the mutations bite
    assert time.perf_counter() - t0 < 60
    once = run_fuzz({"s300": 200, "control": 200}, seed=3)
    twice = run_fuzz({"s300": 200, "control": 200}, seed=3)
    assert [(r.accepted, r.rejected) for r in once.values()] == [
        (r.accepted, r.rejected) for r in twice.values()
    ]
    assert not list(tmp_path.glob("inflight-*"))


def test_inputs_are_a_function_of_seed_target_and_index(tmp_path: Path) -> None:
    target = MapTarget(tmp_path / "m")
    a = [target.generate(fuzz._input_rng(7, "map", i)) for i in (0, 5, 99)]
    b = [target.generate(fuzz._input_rng(7, "map", i)) for i in (0, 5, 99)]
    assert a == b and a[0] != target.generate(fuzz._input_rng(8, "map", 0))


def test_a_crash_is_saved_with_a_reproducer_that_raises_it_again(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken_load_map(*_args: Any, **_kw: Any) -> TopoMap:
        raise KeyError("images")  # what a loader bug looks like

    target = MapTarget(tmp_path / "work")
    monkeypatch.setattr("app.topomap.load_map", broken_load_map)
    res = run_range(target, 1, 0, 5, tmp_path / "out")
    assert (
        res.crashes == 5 and len(res.signatures) == 1 and next(iter(res.signatures)).startswith("KeyError@")
    )
    saved = sorted((tmp_path / "out").glob("map-*.json"))
    assert len(saved) == fuzz.KEEP_PER_SIGNATURE
    assert saved[0].with_suffix(".bin").is_file() and saved[0].with_suffix(".py").is_file()
    record = json.loads(saved[0].read_text())
    assert record["target"] == "map" and record["error"] == "KeyError: 'images'"
    with pytest.raises(KeyError, match="images"):
        fuzz.replay(saved[0])


class _Spin(Target):
    name = "spin"

    def execute(self, inp: FuzzInput) -> str:
        t0 = time.process_time()
        while time.process_time() - t0 < float(inp.meta["cpu_s"]):
            pass
        return "accepted"


def test_slow_and_endless_inputs_are_hangs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = _Spin(tmp_path)
    # _Alarm and run_one read ABORT_S and HANG_CPU_S from app.fuzz.runner: patch them there.
    monkeypatch.setattr("app.fuzz.runner.HANG_CPU_S", 0.02)
    assert run_one(target, FuzzInput(b"", {"cpu_s": 0.0}))[0] == "accepted"
    outcome, _wall, cpu, error = run_one(target, FuzzInput(b"", {"cpu_s": 0.05}))
    assert outcome == "hang" and cpu >= 0.05 and isinstance(error, TimeoutError)
    monkeypatch.setattr("app.fuzz.runner.ABORT_S", 0.05)  # an input that never ends is stopped by SIGALRM
    with fuzz._Alarm() as alarm:
        outcome, wall, _cpu, error = run_one(target, FuzzInput(b"", {"cpu_s": math.inf}), alarm)
    assert outcome == "hang" and wall < 5 and "still running" in str(error)


def test_the_fuzz_command_prints_the_table_and_exits_0(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert (
        main(["fuzz", "--target", "control", "--inputs", "300", "--seed", "2", "--out", str(tmp_path)]) == 0
    )
    out = capsys.readouterr().out
    assert out.splitlines()[0].split()[:6] == ["target", "inputs", "accepted", "rejected", "crashes", "hangs"]
    assert out.splitlines()[1].split()[:2] == ["control", "300"]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["targets"][0]["inputs"] == 300 and summary["targets"][0]["crashes"] == 0
