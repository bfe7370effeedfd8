"""Fault codes of the PLC contract (docs/contracts.md, "Fault codes") and the typed error.

Every refusal anywhere in cellctl (solver, config, drivers) is a `CellFault` that
carries one of these codes, so the runtime can hand it to the PLC unchanged.
"""

from __future__ import annotations

from enum import IntEnum
from typing import Self


class FaultCode(IntEnum):
    """The contract's `fault_code` register values."""

    NONE = 0
    ESTOP = 1
    GUARD_OPEN = 2
    PLC_LOST = 3
    ROBOT_LOST = 4
    ROBOT_ERROR = 5
    ROBOT_TIMEOUT = 6
    MOCAP_LOST = 7
    MARKERS_INVALID = 8
    OUT_OF_LIMITS = 9
    NOT_CALIBRATED = 10
    UNKNOWN_RECIPE = 11
    CALIBRATION_INVALID = 12
    ROBOT_NOT_READY = 13
    POSITION_NOT_REACHED = 14
    CALIBRATION_DRIFT = 15
    RECORDING_FAILED = 16
    INTERNAL = 99


class CellFault(Exception):
    """A refusal with the contract fault code it maps to and a reason a person can act on."""

    code: FaultCode = FaultCode.INTERNAL

    def __init__(self, reason: str, code: FaultCode | None = None) -> None:
        super().__init__(reason)
        self.reason = reason
        if code is not None:
            self.code = code

    def __str__(self) -> str:
        return f"{self.code.name}: {self.reason}"

    def as_value(self) -> Self:
        """This fault kept as an answer (a frame's or a window's refusal), without the
        traceback of its raise and the exception it was raised handling: a traceback holds
        every frame up the stack with its locals, so a kept fault made a reference cycle
        that held a replay's whole batch of cycles alive until the collector found it."""
        self.__context__ = self.__cause__ = None
        return self.with_traceback(None)


class MarkersInvalid(CellFault):
    code = FaultCode.MARKERS_INVALID


class OutOfLimits(CellFault):
    code = FaultCode.OUT_OF_LIMITS


class CalibrationInvalid(CellFault):
    code = FaultCode.CALIBRATION_INVALID


class NotCalibrated(CellFault):
    code = FaultCode.NOT_CALIBRATED


class UnknownRecipe(CellFault):
    code = FaultCode.UNKNOWN_RECIPE


class PositionNotReached(CellFault):
    """The plate is outside its tolerance after the allowed corrections, or a correction
    would be larger than `verify.max_correction_mm` / `_deg`."""

    code = FaultCode.POSITION_NOT_REACHED


class CalibrationDrift(CellFault):
    """The tool markers at home disagree with the calibration, confirmed by a second look."""

    code = FaultCode.CALIBRATION_DRIFT
