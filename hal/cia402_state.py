"""CiA-402 power state machine and CiA-301/402 emergency codes: pure functions, no I/O.

Both sides use it: the drive client (``hal.cia402``) decodes the statusword and picks the one
controlword to send each cycle; the drive emulator (``hal.sim.drive_emulator``) decodes the
controlword into a device command and encodes its state back into a statusword.
Everything here is a function of its inputs, so the tables are tested without a bus.
"""

from __future__ import annotations

import enum

from hal.types import DrivePowerState

# ----------------------------------------------------------------------------------- statusword

# (mask, value, state) from CiA-402 (IEC 61800-7-201) table "statusword state coding".
STATUSWORD_STATES: tuple[tuple[int, int, DrivePowerState], ...] = (
    (0x4F, 0x00, DrivePowerState.NOT_READY),
    (0x4F, 0x40, DrivePowerState.SWITCH_ON_DISABLED),
    (0x6F, 0x21, DrivePowerState.READY_TO_SWITCH_ON),
    (0x6F, 0x23, DrivePowerState.SWITCHED_ON),
    (0x6F, 0x27, DrivePowerState.OPERATION_ENABLED),
    (0x6F, 0x07, DrivePowerState.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, DrivePowerState.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, DrivePowerState.FAULT),
)

SW_VOLTAGE_ENABLED = 1 << 4  # high (DC-link) voltage is applied to the power stage
SW_QUICK_STOP = 1 << 5  # 0 = a quick stop is being executed (active low)
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9  # the controlword is obeyed (drive is under fieldbus control)
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11


def decode_statusword(statusword: int) -> DrivePowerState:
    """The power state a statusword reports; UNKNOWN for a bit pattern no state matches."""
    for mask, value, state in STATUSWORD_STATES:
        if statusword & mask == value:
            return state
    return DrivePowerState.UNKNOWN


def voltage_enabled(statusword: int) -> bool:
    """Bit 4: the power stage has its supply (cleared on DC-link under-voltage or an open STO relay)."""
    return bool(statusword & SW_VOLTAGE_ENABLED)


def encode_statusword(
    state: DrivePowerState,
    *,
    voltage: bool,
    target_reached: bool = False,
    remote: bool = True,
    warning: bool = False,
) -> int:
    """The statusword a drive in ``state`` sends (the emulator's side of the table).

    Bit 5 (quick stop, active low) is set in every state where the table leaves it free except
    the quick-stop state itself, as real drives do.
    """
    values = {s: v for _, v, s in STATUSWORD_STATES}
    if state not in values:
        raise ValueError(f"{state} has no statusword (only the CiA-402 states have one)")
    word = values[state]
    if state in (
        DrivePowerState.READY_TO_SWITCH_ON,
        DrivePowerState.SWITCHED_ON,
        DrivePowerState.OPERATION_ENABLED,
    ):
        word |= SW_QUICK_STOP
    if voltage:
        word |= SW_VOLTAGE_ENABLED
    if remote:
        word |= SW_REMOTE
    if target_reached:
        word |= SW_TARGET_REACHED
    if warning:
        word |= SW_WARNING
    return word


# ---------------------------------------------------------------------------------- controlword

CW_DISABLE_VOLTAGE = 0x00
CW_QUICK_STOP = 0x02
CW_SHUTDOWN = 0x06
CW_SWITCH_ON = 0x07
CW_ENABLE_OPERATION = 0x0F
CW_FAULT_RESET = 0x80  # acts on the 0 -> 1 edge of bit 7 only


class PowerTarget(enum.Enum):
    """What the client asks of a drive; ``next_controlword`` walks the drive there one step a cycle."""

    ENABLED = "enabled"  # operation enabled: follows the target velocity
    DISABLED = "disabled"  # switch on disabled: power stage off
    QUICK_STOP = "quick_stop"  # decelerate on the quick-stop ramp, then stay stopped
    FAULT_RESET = "fault_reset"  # the 0 -> 0x80 edge that clears a fault


_S = DrivePowerState

# One controlword per (state, target): the CiA-402 transition toward the target. States with
# no transition toward it get a word that keeps the drive where it is.
_CONTROLWORD: dict[PowerTarget, dict[DrivePowerState, int]] = {
    PowerTarget.ENABLED: {
        _S.NOT_READY: CW_DISABLE_VOLTAGE,  # the drive leaves this state on its own
        _S.SWITCH_ON_DISABLED: CW_SHUTDOWN,  # transition 2
        _S.READY_TO_SWITCH_ON: CW_SWITCH_ON,  # transition 3
        _S.SWITCHED_ON: CW_ENABLE_OPERATION,  # transition 4
        _S.OPERATION_ENABLED: CW_ENABLE_OPERATION,  # stay
        # Transition 16 where the quick stop option code allows it; other drives ignore it and
        # drop to switch on disabled by themselves once stopped, and the walk goes on from there.
        _S.QUICK_STOP_ACTIVE: CW_ENABLE_OPERATION,
        _S.FAULT_REACTION_ACTIVE: CW_DISABLE_VOLTAGE,  # never auto-reset: fault_reset() is explicit
        _S.FAULT: CW_DISABLE_VOLTAGE,
        # Not knowing the state (no statusword yet, or silent): stop, whatever state it is in.
        _S.UNKNOWN: CW_QUICK_STOP,
        _S.SILENT: CW_QUICK_STOP,
    },
    PowerTarget.DISABLED: {
        _S.NOT_READY: CW_DISABLE_VOLTAGE,
        _S.SWITCH_ON_DISABLED: CW_DISABLE_VOLTAGE,
        _S.READY_TO_SWITCH_ON: CW_DISABLE_VOLTAGE,  # transition 7
        _S.SWITCHED_ON: CW_SHUTDOWN,  # transition 6: the drive's shutdown option code applies
        _S.OPERATION_ENABLED: CW_SHUTDOWN,  # transition 8 (brakes per 0x605B, then torque off)
        _S.QUICK_STOP_ACTIVE: CW_QUICK_STOP,  # let the quick stop finish, it ends disabled
        _S.FAULT_REACTION_ACTIVE: CW_DISABLE_VOLTAGE,
        _S.FAULT: CW_DISABLE_VOLTAGE,
        _S.UNKNOWN: CW_QUICK_STOP,
        _S.SILENT: CW_QUICK_STOP,
    },
    PowerTarget.QUICK_STOP: dict.fromkeys(DrivePowerState, CW_QUICK_STOP),
}


def next_controlword(state: DrivePowerState, target: PowerTarget, last_controlword: int) -> int:
    """The one controlword to send this cycle to move a drive in ``state`` toward ``target``.

    Non-blocking by construction: the caller sends the word, and the next cycle's statusword
    says where the drive went. A fault reset is a rising edge of bit 7 spread over two cycles:
    0x00 first (unless the last word already had bit 7 clear and was 0x00), then 0x80; a drive
    still in fault after that gets the edge again.
    """
    if target is PowerTarget.FAULT_RESET:
        if state in (DrivePowerState.FAULT, DrivePowerState.FAULT_REACTION_ACTIVE):
            return CW_FAULT_RESET if last_controlword == CW_DISABLE_VOLTAGE else CW_DISABLE_VOLTAGE
        return CW_DISABLE_VOLTAGE
    return _CONTROLWORD[target][state]


class DeviceCommand(enum.Enum):
    """The device command a controlword encodes (CiA-402 table "command coding")."""

    SHUTDOWN = "shutdown"
    SWITCH_ON = "switch_on"
    ENABLE_OPERATION = "enable_operation"
    DISABLE_OPERATION = "disable_operation"
    DISABLE_VOLTAGE = "disable_voltage"
    QUICK_STOP = "quick_stop"
    FAULT_RESET = "fault_reset"
    NONE = "none"  # bits 0-3 match no command (e.g. 0x01): the drive ignores it


def decode_controlword(controlword: int, previous: int) -> DeviceCommand:
    """Device command from a controlword and the one before it (for the bit-7 edge)."""
    if controlword & 0x80 and not previous & 0x80:
        return DeviceCommand.FAULT_RESET
    low = controlword & 0x0F
    if not low & 0x02:
        return DeviceCommand.DISABLE_VOLTAGE  # xxxx xx0x
    if not low & 0x04:
        return DeviceCommand.QUICK_STOP  # xxxx x01x
    if low & 0x07 == 0x06:
        return DeviceCommand.SHUTDOWN  # xxxx x110
    if low == 0x07:
        return DeviceCommand.SWITCH_ON  # 0111 (switch on / disable operation: by state)
    if low == 0x0F:
        return DeviceCommand.ENABLE_OPERATION
    return DeviceCommand.NONE


# ----------------------------------------------------------------------------------------- EMCY

# Error codes drive firmware sends (CiA-301 communication, CiA-402 drive codes, and common
# manufacturer uses of the generic classes).
EMCY_TEXTS: dict[int, str] = {
    0x0000: "error reset / no error",
    0x1000: "generic error",
    0x2220: "continuous over-current inside the device",
    0x2310: "over-current (continuous, output side)",
    0x2320: "short circuit or earth leakage (output side)",
    0x2330: "earth leakage (output side)",
    0x2340: "short circuit (output side)",
    0x3100: "mains voltage",
    0x3210: "DC-link over-voltage",
    0x3220: "DC-link under-voltage",
    0x3230: "DC-link load error",
    0x4210: "device over-temperature",
    0x4310: "drive over-temperature",
    0x4320: "drive under-temperature",
    0x5113: "logic supply low",
    0x5441: "drive disabled by its enable input (STO)",
    0x5442: "negative limit switch active",
    0x5443: "positive limit switch active",
    0x5530: "EEPROM data error",
    0x6100: "internal software error",
    0x6320: "parameter error",
    0x7121: "motor blocked",
    0x7300: "sensor error",
    0x7305: "incremental encoder fault",
    0x7500: "communication error",
    0x8110: "CAN overrun (frames lost)",
    0x8120: "CAN error passive",
    0x8130: "heartbeat or life guard error",
    0x8140: "recovered from CAN bus-off",
    0x8141: "CAN bus-off",
    0x8150: "CAN-ID collision",
    0x8210: "PDO not processed: length error",
    0x8220: "PDO length exceeded",
    0x8240: "unexpected SYNC length",
    0x8250: "RPDO timeout",
    0x8311: "excess torque",
    0x8331: "I2t (motor overload) protection",
    0x8400: "velocity control error",
    0x8611: "following error",
    0x9000: "external error",
    0xFF00: "device specific",
}

# Classes by high byte (CiA-301 table "emergency error codes"), then by high nibble.
_EMCY_CLASS_BYTE: dict[int, str] = {
    0x10: "generic error",
    0x21: "current, device input side",
    0x22: "current inside the device",
    0x23: "current, device output side",
    0x31: "mains voltage",
    0x32: "voltage inside the device",
    0x33: "output voltage",
    0x41: "ambient temperature",
    0x42: "device temperature",
    0x50: "device hardware",
    0x61: "internal software",
    0x62: "user software",
    0x63: "data set",
    0x70: "additional modules",
    0x81: "communication",
    0x82: "protocol error",
    0x90: "external error",
    0xF0: "additional functions",
    0xFF: "device specific",
}
_EMCY_CLASS_NIBBLE: dict[int, str] = {
    0x2: "current",
    0x3: "voltage",
    0x4: "temperature",
    0x5: "device hardware",
    0x6: "device software",
    0x7: "additional modules",
    0x8: "monitoring",
}


def emcy_text(code: int) -> str:
    """A short description of an EMCY error code; unknown codes get their CiA-301 class."""
    if code in EMCY_TEXTS:
        return EMCY_TEXTS[code]
    if code & 0xFF00 == 0:
        return EMCY_TEXTS[0x0000]
    high = code >> 8
    if high in _EMCY_CLASS_BYTE:
        return f"{_EMCY_CLASS_BYTE[high]} error"
    if high >> 4 in _EMCY_CLASS_NIBBLE:
        return f"{_EMCY_CLASS_NIBBLE[high >> 4]} error"
    return "unknown error class"


# Error register (0x1001) bits that go with an EMCY of each class: the emulator sends them.
ERROR_REGISTER_GENERIC = 0x01
ERROR_REGISTER_CURRENT = 0x02
ERROR_REGISTER_VOLTAGE = 0x04
ERROR_REGISTER_TEMPERATURE = 0x08
ERROR_REGISTER_COMMUNICATION = 0x10


def error_register_for(code: int) -> int:
    """The error register value a drive reports with ``code`` (bit 0 is set with any error)."""
    if code & 0xFF00 == 0:
        return 0
    bits = ERROR_REGISTER_GENERIC
    nibble = code >> 12
    if nibble == 0x2:
        bits |= ERROR_REGISTER_CURRENT
    elif nibble == 0x3:
        bits |= ERROR_REGISTER_VOLTAGE
    elif nibble == 0x4:
        bits |= ERROR_REGISTER_TEMPERATURE
    elif nibble == 0x8 and code >> 8 in (0x81, 0x82):
        bits |= ERROR_REGISTER_COMMUNICATION
    return bits


# ------------------------------------------------------------------------------------------ NMT

NMT_STATE_NAMES: dict[int, str] = {
    0x00: "boot-up",
    0x04: "stopped",
    0x05: "operational",
    0x7F: "pre-operational",
}
NMT_OPERATIONAL = 0x05
NMT_PRE_OPERATIONAL = 0x7F
NMT_STOPPED = 0x04
NMT_BOOTUP = 0x00

NMT_CMD_START = 0x01
NMT_CMD_STOP = 0x02
NMT_CMD_PRE_OPERATIONAL = 0x80
NMT_CMD_RESET_NODE = 0x81
NMT_CMD_RESET_COMMUNICATION = 0x82


def nmt_state_name(state: int | None) -> str:
    if state is None:
        return "unknown (no heartbeat)"
    return NMT_STATE_NAMES.get(state, f"0x{state:02X}")
