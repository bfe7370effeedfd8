"""docs/contracts.md says what cellctl implements and marks the rest planned: checked
against the code's own enums, so that no PLC programmer is misled by the page."""

from __future__ import annotations

import re
from pathlib import Path

from cellctl.contract import State, StatusBit
from cellctl.faults import FaultCode

DOC = (Path(__file__).resolve().parent.parent / "docs" / "contracts.md").read_text()


def _fault_rows() -> dict[int, tuple[str, str]]:
    """code -> (name, text) of the fault table."""
    rows = re.findall(r"^\| (\d+) \| `([A-Z_]+)` \| (.*) \|$", DOC, re.M)
    return {int(code): (name, text) for code, name, text in rows}


#: codes defined but not yet raised by the running cell (none since issue 12 wired the
#: closed loop's faults 14 and 15), with their issue
DEFINED_NOT_YET_RAISED: dict[FaultCode, int] = {}


def test_every_fault_code_is_in_the_table_and_every_other_is_planned() -> None:
    rows = _fault_rows()
    for code in FaultCode:
        if code is FaultCode.NONE:
            continue
        assert rows[int(code)][0] == code.name, code
        planned = re.match(r"\*planned, issue (\d+):\*", rows[int(code)][1])
        if code in DEFINED_NOT_YET_RAISED:
            assert planned and int(planned.group(1)) == DEFINED_NOT_YET_RAISED[code], code
        else:
            assert not planned, code  # implemented
    for value, (name, text) in rows.items():
        if value not in {int(c) for c in FaultCode}:
            assert re.match(r"\*planned, issue \d+:\*", text), (value, name)


def test_states_and_status_bits_not_in_the_code_are_planned() -> None:
    (states,) = re.findall(r"^\| 100 \| `state` \| (.*) \|$", DOC, re.M)
    for value, name in re.findall(r"(\d+) ([A-Z][A-Za-z]+)", states):
        if int(value) in {int(s) for s in State}:
            assert State(int(value)).name == name
        else:
            after = states[states.index(f"{value} {name}"):]
            assert "planned, issue" in after.split(", 9 Fault")[0], name
    (status,) = re.findall(r"^\| 101 \| `status` \| (.*) \|$", DOC, re.M)
    implemented, _, planned = status.partition("*planned")
    for bit, name in re.findall(r"bit (\d) `([A-Z_]+)`", implemented):
        assert StatusBit[name] == 1 << int(bit)
    for _, name in re.findall(r"bit (\d) `([A-Z_]+)`", planned):
        assert name not in StatusBit.__members__, name
    assert not planned or re.match(r"(,|:)? ?issue \d+", planned), planned


def test_the_closed_loop_registers_are_implemented() -> None:
    """Registers 112-115 (issue 12) are written by a cell with tool markers."""
    for register in (112, 113, 114, 115):
        (row,) = re.findall(rf"^\| {register} \| `\w+` \| (.*) \|$", DOC, re.M)
        assert "planned" not in row, register
    assert "planned, issue 12" not in DOC


def test_the_contract_page_is_the_one_cited() -> None:
    assert "CONTRACTS.md" not in DOC and "SOLVER_NOTES" not in DOC
    assert "a blip of 3-15 ms during a motion was measured to go unseen" in DOC
