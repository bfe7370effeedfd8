"""argparse value types that refuse an out-of-range number when the command line is
parsed: one line naming the option and the range, exit 2 (never a traceback later)."""

from __future__ import annotations

import argparse
from collections.abc import Callable


def _number(kind: type[int] | type[float], low: float | None, high: float | None,
            low_open: bool = False) -> Callable[[str], int | float]:
    def parse(text: str) -> int | float:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
        too_low = low is not None and (value <= low if low_open else value < low)
        if too_low or (high is not None and value > high):
            lo = "" if low is None else f"{'>' if low_open else '>='} {low:g}"
            hi = "" if high is None else f"<= {high:g}"
            raise argparse.ArgumentTypeError(
                f"{text} is out of range: expected {' and '.join(filter(None, (lo, hi)))}")
        return value
    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


#: a TCP port to listen on; 0 lets the system choose a free one
port = _number(int, 0, 65535)
#: a value a holding register can hold
register_value = _number(int, 0, 65535)
#: a Modbus unit id
unit_id = _number(int, 0, 247)
#: a baud rate: more than 0
positive_int = _number(int, 0, None, low_open=True)
#: a count or a seed: 0 or more
non_negative_int = _number(int, 0, None)
#: a duration, a pause, a noise level: 0 or more
non_negative = _number(float, 0, None)
#: a rate, a speed, a scale factor: more than 0
positive = _number(float, 0, None, low_open=True)
#: a probability
probability = _number(float, 0, 1)
