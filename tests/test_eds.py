"""Object dictionaries: the real Technosoft iPOS EDS, the built-in CiA-402 dictionary, corrupt files."""

from __future__ import annotations

import io
import shutil
from pathlib import Path

import canopen
import pytest
from canopen.objectdictionary import ObjectDictionary, ODArray, ODRecord, ODVariable, datatypes

from hal.cia402 import PROFILES, builtin_dictionary, check_dictionary, load_dictionary, open_cia402
from hal.config import DriveConfig
from hal.types import HalOpenError

GENERIC = PROFILES["generic"]
TECHNOSOFT = PROFILES["technosoft-ipos"]

CIA402_TYPES = {
    0x6040: datatypes.UNSIGNED16,  # controlword
    0x6041: datatypes.UNSIGNED16,  # statusword
    0x6060: datatypes.INTEGER8,  # modes of operation
    0x6061: datatypes.INTEGER8,  # modes of operation display
    0x606C: datatypes.INTEGER32,  # velocity actual value
    0x60FF: datatypes.INTEGER32,  # target velocity
}


@pytest.fixture
def eds(shared_data: Path, tmp_path: Path) -> Path:
    """A private copy of the real drive's EDS (the shared data is read-only)."""
    copy = tmp_path / "technosoft-ipos.eds"
    shutil.copyfile(shared_data / "canopen-eds" / "technosoft-ipos.eds", copy)
    return copy


def var(od: ObjectDictionary, index: int) -> ODVariable:
    """``od[index]``, known to be a variable (canopen types it as variable, array or record)."""
    obj = od[index]
    assert isinstance(obj, ODVariable), hex(index)
    return obj


def subs(od: ObjectDictionary, index: int) -> ODRecord | ODArray:
    """``od[index]``, known to have sub-indices (a record or an array)."""
    obj = od[index]
    assert isinstance(obj, (ODRecord, ODArray)), hex(index)
    return obj


def test_real_eds_resolves_the_cia402_objects_with_their_types(eds: Path) -> None:
    od = canopen.import_od(str(eds), 3)
    for index, data_type in CIA402_TYPES.items():
        obj = od[index]
        assert isinstance(obj, ODVariable), hex(index)
        assert obj.data_type == data_type, hex(index)
    assert var(od, 0x6040).pdo_mappable and var(od, 0x60FF).pdo_mappable and var(od, 0x606C).pdo_mappable
    assert var(od, 0x6040).writable and not var(od, 0x6041).writable


def test_real_eds_pdo_mapping_objects(eds: Path) -> None:
    od = canopen.import_od(str(eds), 3)
    for index, first in ((0x1600, 0x60400010), (0x1A00, 0x60410010)):
        record = od[index]
        assert isinstance(record, ODRecord)
        assert record[0].data_type == datatypes.UNSIGNED8 and record[0].writable
        for sub in range(1, 9):
            assert record[sub].data_type == datatypes.UNSIGNED32
        assert record[1].default == first
    assert subs(od, 0x1400)[1].default == 0x203  # $NODEID + 0x200, resolved for node 3
    assert subs(od, 0x1800)[1].default == 0x183
    assert 5 in subs(od, 0x1800) and 5 not in subs(od, 0x1400)  # TPDO event timer; no RPDO deadline object
    assert 0x6084 not in od  # the iPOS has no separate profile deceleration


def test_real_eds_passes_the_client_check(eds: Path) -> None:
    od = load_dictionary(str(eds), 1, TECHNOSOFT)
    assert var(od, 0x6083).data_type == datatypes.UNSIGNED32


def test_builtin_dictionary_passes_the_check_and_survives_an_eds_round_trip() -> None:
    od = builtin_dictionary(4)
    check_dictionary(od, "built-in", GENERIC)
    text = io.StringIO()
    canopen.export_od(od, text, doc_type="eds")
    text.seek(0)
    text.name = "builtin.eds"  # import_od picks the format from the name
    again = canopen.import_od(text, 4)
    check_dictionary(again, "exported built-in", GENERIC)
    assert subs(again, 0x1400)[1].default == 0x204
    assert subs(again, 0x1400)[5].data_type == datatypes.UNSIGNED16


def _corrupt(eds: Path, how: str) -> None:
    text = eds.read_text()
    if how == "binary":
        eds.write_bytes(bytes(range(256)) * 4)
    elif how == "cut-mid-section":
        eds.write_text(text[: len(text) // 3])
    elif how == "cut-before-cia402":
        eds.write_text(text[: text.index("[6040]")])
    elif how == "bad-number":
        eds.write_text(
            text.replace(
                "[60FF]\nParameterName=Target velocity\nObjectType=0x7\nDataType=0x0004",
                "[60FF]\nParameterName=Target velocity\nObjectType=0x7\nDataType=0xZZ",
            )
        )
    elif how == "no-header":
        eds.write_text("[6040\nParameterName=Controlword\n")
    elif how == "duplicate":
        eds.write_text(text + "\n[6040]\nParameterName=again\n")
    elif how == "wrong-type":
        eds.write_text(
            text.replace(
                "[60FF]\nParameterName=Target velocity\nObjectType=0x7\nDataType=0x0004",
                "[60FF]\nParameterName=Target velocity\nObjectType=0x7\nDataType=0x0007",
            )
        )
    elif how == "empty":
        eds.write_text("")
    else:
        raise AssertionError(how)


@pytest.mark.parametrize(
    ("how", "says"),
    [
        ("binary", "corrupt"),
        ("cut-mid-section", "corrupt"),
        ("cut-before-cia402", "0x6040 .controlword. is missing"),
        ("bad-number", "corrupt"),
        ("no-header", "corrupt"),
        ("duplicate", "corrupt"),
        ("wrong-type", "0x60FF .target velocity. has data type UNSIGNED32, expected INTEGER32"),
        ("empty", "is missing"),
    ],
)
@pytest.mark.filterwarnings("ignore:The 'warn' method is deprecated:DeprecationWarning")  # canopen's own
def test_a_corrupt_eds_is_an_open_error_naming_the_file(eds: Path, how: str, says: str) -> None:
    _corrupt(eds, how)
    with pytest.raises(HalOpenError, match=says) as err:
        load_dictionary(str(eds), 1, TECHNOSOFT)
    assert str(eds) in str(err.value)
    assert "\n" not in str(err.value)


def test_open_with_a_corrupt_eds_fails_before_touching_the_bus(eds: Path) -> None:
    _corrupt(eds, "binary")
    cfg = DriveConfig(interface="socketcan", channel="can9", eds=str(eds), profile="technosoft-ipos")
    with pytest.raises(HalOpenError, match=r"technosoft-ipos\.eds is corrupt"):
        open_cia402(cfg)  # the EDS is read first: the missing can9 is not what it reports


def test_a_missing_eds_is_an_open_error(tmp_path: Path) -> None:
    with pytest.raises(HalOpenError, match=r"nothere\.eds: no such file"):
        load_dictionary(str(tmp_path / "nothere.eds"), 1, GENERIC)
