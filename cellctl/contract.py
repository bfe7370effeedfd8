"""The PLC wire contract's register-level values (docs/contracts.md section 1), defined once.

Register values, bit positions and register offsets only: the PLC driver, its simulator,
the state rules and the runtime all import them from here, so a number of the contract
exists in one place. They are wire constants, not the state machine: `State` is what the
`state` register holds, and cellctl.states builds its rules on it.
"""

from __future__ import annotations

from enum import IntEnum, IntFlag
from typing import NamedTuple


class State(IntEnum):
    """Values of the `state` register (the machine's states carry these names)."""

    Idle = 0
    Calibrated = 1
    Measuring = 2
    Moving = 3
    AwaitingWeld = 4
    Reset = 5
    #: the move is done: the plate is measured against the casting and corrective moves
    #: may follow (only in a cell with tool markers)
    Verifying = 6
    Fault = 9


class StatusBit(IntFlag):
    """Bits of the `status` register."""

    READY = 1
    BUSY = 2
    IN_POSITION = 4
    FAULT = 8
    CALIBRATED = 16
    RECORDING_OK = 32  #: the recorder is writing and flushing (free space above the reserve)
    ROBOT_LINK_OK = 64  #: the robot link is up and answering
    MOCAP_LINK_OK = 128  #: marker frames are arriving


class Command(IntFlag):
    """Bits of the `command` (and `command_ack`) register."""

    START = 1
    WELD_DONE = 2
    RESET = 4
    CALIBRATE = 8


ALL_COMMANDS = int(Command.START | Command.WELD_DONE | Command.RESET | Command.CALIBRATE)


class Safety(NamedTuple):
    """The `safety` register: motion is allowed only while all three are true."""

    estop_ok: bool
    guard_ok: bool
    robot_ready: bool

    @property
    def all_ok(self) -> bool:
        return self.estop_ok and self.guard_ok and self.robot_ready

    @classmethod
    def from_register(cls, value: int) -> Safety:
        return cls(bool(value & 1), bool(value & 2), bool(value & 4))

    def to_register(self) -> int:
        return int(self.estop_ok) | int(self.guard_ok) << 1 | int(self.robot_ready) << 2


#: no bit healthy: what cellctl assumes before the first read and while the PLC is lost
SAFETY_NONE = Safety(False, False, False)

# Register offsets from the block bases (`plc.command_base`, `plc.status_base`).
REG_COMMAND = 0
REG_SAFETY = 1
REG_VALVE_CODE = 2
REG_PLC_HEARTBEAT = 3
COMMAND_BLOCK_SIZE = 4

REG_STATE = 0
REG_STATUS = 1
REG_FAULT_CODE = 2
REG_PC_HEARTBEAT = 3
REG_CYCLE_COUNT = 4
REG_COMMAND_ACK = 5
REG_LAST_MOTION = 6  # six registers: x y z (0.1 mm), o a t (0.01 deg)
STATUS_BLOCK_SIZE = 12
#: a cell with tool markers (closed loop) writes four more (112-115 with base 100)
REG_ACHIEVED_MM = 12  # 0.01 mm, unsigned saturating
REG_ACHIEVED_DEG = 13  # 0.001 degree
REG_DRIFT_MM = 14  # 0.01 mm
REG_CORRECTIONS = 15
CLOSED_LOOP_BLOCK_SIZE = 16
#: closed-loop register counts per unit: achieved mm, achieved degree, drift mm
CLOSED_LOOP_SCALE = (100.0, 1000.0, 100.0)

#: last_motion scale per component: register counts per mm (x y z) and per degree (o a t)
MOTION_SCALE = (10.0, 10.0, 10.0, 100.0, 100.0, 100.0)
