"""The audit as one self-contained HTML page with charts, for an auditor offline.

Over `replay()`'s rows: per valve code the counts and positioning figures, an
individuals control chart of the marker residual, the calibration history, a Pareto
chart of faults, the cycle-time distribution and every cycle that is not `verified`.
Charts are inline SVG drawn by matplotlib (Agg, no display, no network); the page
loads nothing from anywhere (no scripts, fonts, images or styles from a URL).
"""

from __future__ import annotations

import html
import io
import math
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import TYPE_CHECKING

import numpy as np

from cellctl.audit.replay import AuditRow, ReplayResult, totals
from cellctl.audit.verify import FAILING, Verdict

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

#: the I-chart's limits: mean ± 2.66 × mean moving range (3 sigma, with d2 = 1.128)
I_CHART_FACTOR = 2.66


@dataclass(frozen=True)
class ControlLimits:
    """An individuals chart's centre line and limits, from the moving range of 2."""

    mean: float
    moving_range: float  #: mean |x[i] - x[i-1]|
    lower: float
    upper: float

    @classmethod
    def of(cls, values: Sequence[float]) -> ControlLimits:
        x = np.asarray(values, dtype=float)
        mean = float(x.mean())
        mr = float(np.abs(np.diff(x)).mean()) if len(x) > 1 else 0.0
        return cls(mean, mr, mean - I_CHART_FACTOR * mr, mean + I_CHART_FACTOR * mr)

    def outside(self, values: Sequence[float]) -> list[int]:
        """Indices of the points beyond the limits."""
        return [i for i, v in enumerate(values) if v < self.lower or v > self.upper]


@dataclass(frozen=True)
class Spread:
    """Mean, 95th percentile and maximum of a figure over cycles."""

    n: int
    mean: float
    p95: float
    max: float

    @classmethod
    def of(cls, values: Sequence[float]) -> Spread | None:
        if not values:
            return None
        x = np.asarray(values, dtype=float)
        return cls(len(x), float(x.mean()), float(np.percentile(x, 95)), float(x.max()))


def angle_spread(degrees: Sequence[float]) -> float:
    """Standard deviation of angles about their circular mean (so -179 and 179 are 2 apart)."""
    a = np.radians(np.asarray(degrees, dtype=float))
    centre = math.atan2(float(np.sin(a).mean()), float(np.cos(a).mean()))
    return float(np.degrees(np.std((a - centre + np.pi) % (2 * np.pi) - np.pi)))


@dataclass(frozen=True)
class ValveFigures:
    valve_code: int | None
    cycles: int
    verdicts: Counter[Verdict]
    motion_std: dict[str, float]  #: per axis over moved cycles: mm (x y z), deg (o a t)
    rms: Spread | None  #: the solve's RMS marker residual, mm
    residual_max: Spread | None  #: the largest marker residual, mm
    achieved_mm: Spread | None  #: closed loop only
    achieved_deg: Spread | None


def valve_figures(rows: Sequence[AuditRow]) -> list[ValveFigures]:
    """The production cycles' figures per valve code, in code order."""
    by_code: dict[int | None, list[AuditRow]] = {}
    for r in rows:
        if r.kind == "cycle":
            by_code.setdefault(r.valve_code, []).append(r)
    out = []
    for code in sorted(by_code, key=lambda c: (c is None, c or 0)):
        group = by_code[code]
        moved = [r.motion for r in group if r.motion]
        std = {} if len(moved) < 2 else {
            axis: (float(np.std([m[axis] for m in moved])) if axis in "xyz"
                   else angle_spread([m[axis] for m in moved])) for axis in "xyzoat"}
        out.append(ValveFigures(
            code, len(group), Counter(r.verdict for r in group), std,
            Spread.of(_values(group, lambda r: r.rms_mm)),
            Spread.of(_values(group, lambda r: r.residual_max_mm)),
            Spread.of(_values(group, lambda r: r.achieved_mm)),
            Spread.of(_values(group, lambda r: r.achieved_deg))))
    return out


def pareto(rows: Iterable[AuditRow]) -> list[tuple[str, int]]:
    """Faults by code, most frequent first: ("8 MARKERS_INVALID", count)."""
    counts = Counter(" ".join(str(p) for p in (r.fault_code, r.fault_name) if p is not None)
                     or "unnamed" for r in rows if r.fault_code is not None or r.fault_name)
    return counts.most_common()


def _values(rows: Iterable[AuditRow], get: Callable[[AuditRow], float | None]) -> list[float]:
    return [v for v in map(get, rows) if v is not None]


# -- charts ------------------------------------------------------------------------------------

_WIDE, _HIGH = 9.0, 2.8  # inches at 72 dpi in the SVG
_DOTS = 500  #: up to this many points a chart marks each one; beyond, the line alone


def _figure(height: float = _HIGH) -> Figure:
    from matplotlib.figure import Figure  # the Agg canvas; no pyplot, no display

    fig = Figure(figsize=(_WIDE, height))
    # fixed margins: a layout engine would lay the text out again and again (most of the
    # page's time)
    fig.subplots_adjust(left=0.08, right=0.92, bottom=0.6 / height, top=1 - 0.35 / height)
    return fig


def _svg(fig: Figure) -> str:
    """The figure as an inline <svg> element: no XML prologue, no DTD URL, text as text."""
    import matplotlib

    buf = io.StringIO()
    with matplotlib.rc_context({"svg.fonttype": "none", "svg.hashsalt": "cellctl"}):
        fig.savefig(buf, format="svg", metadata={"Date": None, "Creator": None})
    text = buf.getvalue()
    return text[text.index("<svg"):]


def _times(rows: Sequence[AuditRow]) -> np.ndarray:
    """Start times, local, for a time axis."""
    return np.array([datetime.fromtimestamp(r.started) for r in rows], dtype="datetime64[ms]")


def _time_axis(ax: Axes) -> None:
    """Short, level time labels (the date once, at the end of the axis), which fit the fixed
    margins whatever the span: rotated full dates and times are cut off at the bottom."""
    from matplotlib.dates import AutoDateLocator, ConciseDateFormatter

    locator = AutoDateLocator()
    ax.xaxis.set_major_locator(locator)
    ax.xaxis.set_major_formatter(ConciseDateFormatter(locator))


def i_chart(rows: Sequence[AuditRow], title: str) -> tuple[str, ControlLimits] | None:
    """The RMS residual of `rows` over time with its control limits (None below 2 points)."""
    points = [r for r in rows if r.rms_mm is not None]
    if len(points) < 2:
        return None
    values = [r.rms_mm for r in points if r.rms_mm is not None]
    limits = ControlLimits.of(values)
    fig = _figure()
    ax = fig.add_subplot()
    t = _times(points)
    ax.plot(t, values, color="#1f5f99", linewidth=0.7,
            marker="." if len(values) <= _DOTS else None, markersize=2)
    for y, style in ((limits.mean, "-"), (limits.upper, "--"), (limits.lower, "--")):
        ax.axhline(y, color="#444" if style == "-" else "#c33", linestyle=style, linewidth=0.9)
    out = limits.outside(values)
    if out:
        ax.plot([t[i] for i in out], [values[i] for i in out], "o", color="#c33", markersize=4)
    ax.set_title(title, fontsize=10)
    ax.set_ylabel("RMS residual, mm")
    _time_axis(ax)
    return _svg(fig), limits


def calibration_chart(rows: Sequence[AuditRow]) -> str | None:
    points = [r for r in rows if r.rms_mm is not None]
    if len(points) < 2:
        return None
    fig = _figure(2.4)
    ax = fig.add_subplot()
    ax.plot(_times(points), _values(points, lambda r: r.rms_mm), "o-", color="#1f5f99",
            markersize=3)
    ax.set_title("Calibration RMS residual", fontsize=10)
    ax.set_ylabel("mm")
    _time_axis(ax)
    return _svg(fig)


def pareto_chart(faults: Sequence[tuple[str, int]]) -> str:
    fig = _figure(3.2)
    ax = fig.add_subplot()
    labels, counts = [f for f, _ in faults], [n for _, n in faults]
    ax.bar(range(len(counts)), counts, color="#c8702a")
    ax.set_xticks(range(len(labels)), labels, fontsize=8)
    ax.set_ylabel("faults")
    share = ax.twinx()
    cumulative = np.cumsum(counts) / sum(counts) * 100
    share.plot(range(len(counts)), cumulative, "o-", color="#333", markersize=3)
    share.set_ylim(0, 105)
    share.set_ylabel("cumulative %")
    ax.set_title("Faults by code (Pareto)", fontsize=10)
    return _svg(fig)


def duration_chart(durations: Sequence[float]) -> str:
    fig = _figure()
    ax = fig.add_subplot()
    ax.hist(durations, bins=min(50, max(5, len(set(durations)))), color="#4c8a4c")
    ax.set_xlabel("cycle time, s")
    ax.set_ylabel("cycles")
    ax.set_title("Cycle time distribution", fontsize=10)
    return _svg(fig)


# -- the page ----------------------------------------------------------------------------------

_STYLE = """
body { font: 14px/1.4 system-ui, sans-serif; margin: 1.5em auto; max-width: 70em;
       padding: 0 1em; color: #222; }
h1 { font-size: 1.5em; } h2 { font-size: 1.2em; margin-top: 1.6em;
     border-bottom: 1px solid #ccc; } h3 { font-size: 1em; }
table { border-collapse: collapse; margin: 0.5em 0; }
th, td { border: 1px solid #ccc; padding: 2px 6px; text-align: right; }
th { background: #f2f2f2; } td.text, th.text { text-align: left; }
.failed { color: #b00; font-weight: bold; } .passed { color: #070; font-weight: bold; }
svg { max-width: 100%; height: auto; }
"""


def _e(value: object) -> str:
    return html.escape(str(value), quote=True)


def _table(head: Sequence[str], body: Iterable[Sequence[object]],
           text_columns: frozenset[int] = frozenset()) -> str:
    def cell(tag: str, i: int, v: object) -> str:
        css = ' class="text"' if i in text_columns else ""
        return f"<{tag}{css}>{_e(v)}</{tag}>"
    rows = ["<tr>" + "".join(cell("th", i, h) for i, h in enumerate(head)) + "</tr>"]
    rows += ["<tr>" + "".join(cell("td", i, v) for i, v in enumerate(r)) + "</tr>"
             for r in body]
    return "<table>\n" + "\n".join(rows) + "\n</table>"


def _mm(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _spread_cells(s: Spread | None) -> list[str]:
    return ["-"] * 3 if s is None else [_mm(s.mean), _mm(s.p95), _mm(s.max)]


def _when(epoch: float) -> str:
    return datetime.fromtimestamp(epoch).astimezone().strftime("%Y-%m-%d %H:%M:%S %z")


def render(result: ReplayResult, *, title: str = "cellctl audit report",
           selection: str = "") -> str:
    """The report page for an audit's result; `selection` says which files and filters."""
    rows = result.rows
    cycles = [r for r in rows if r.kind == "cycle"]
    calibrations = [r for r in rows if r.kind == "calibration"]
    figures = valve_figures(rows)
    parts = [f"<h1>{_e(title)}</h1>"]
    verdict = "passed" if result.ok else "failed"
    span = f"{_when(rows[0].started)} to {_when(rows[-1].started)}" if rows else "no cycles"
    parts.append(f'<p class="{verdict}">{"AUDIT OK" if result.ok else "AUDIT FAILED"}</p>'
                 f"<p>{_e(span)}; {len(result.files)} file(s). {_e(selection)}</p>")
    parts.append("<pre>" + _e("\n".join(totals(result))) + "</pre>")

    parts.append("<h2>Per valve code</h2>")
    verdicts = [v for v in Verdict if any(f.verdicts[v] for f in figures)]
    parts.append(_table(
        ["valve", "cycles", *[str(v) for v in verdicts],
         *[f"σ {a} {'mm' if a in 'xyz' else 'deg'}" for a in "xyzoat"],
         "RMS mean mm", "RMS p95", "RMS max", "max residual mean mm", "p95", "max"],
        [[f.valve_code if f.valve_code is not None else "-", f.cycles,
          *[f.verdicts[v] for v in verdicts],
          *[_mm(f.motion_std.get(a)) for a in "xyzoat"],
          *_spread_cells(f.rms), *_spread_cells(f.residual_max)] for f in figures]))
    parts.append("<p>σ: the spread (standard deviation) of the motion sent, over the moved "
                 "cycles of the code; angles about their circular mean. RMS: the solve's "
                 "marker residual.</p>")
    if any(f.achieved_mm or f.achieved_deg for f in figures):
        parts.append("<h2>Achieved error (closed loop)</h2>")
        parts.append(_table(
            ["valve", "cycles measured", "mean mm", "p95 mm", "max mm",
             "mean deg", "p95 deg", "max deg"],
            [[f.valve_code if f.valve_code is not None else "-",
              f.achieved_mm.n if f.achieved_mm else 0, *_spread_cells(f.achieved_mm),
              *_spread_cells(f.achieved_deg)]
             for f in figures if f.achieved_mm or f.achieved_deg]))

    parts.append("<h2>Marker residual: individuals control charts</h2>")
    parts.append(f"<p>Centre line: the mean; limits: mean ± {I_CHART_FACTOR} × the mean "
                 "moving range (red dashed); points beyond them in red.</p>")
    for f in figures:
        name = f"valve {f.valve_code}" if f.valve_code is not None else "no valve code"
        chart = i_chart([r for r in cycles if r.valve_code == f.valve_code],
                        f"RMS residual, {name}")
        if chart is None:
            continue
        svg, limits = chart
        beyond = limits.outside([r.rms_mm for r in cycles
                                 if r.valve_code == f.valve_code and r.rms_mm is not None])
        parts.append(f"<h3>{_e(name)}</h3>{svg}<p>mean {limits.mean:.4f} mm, limits "
                     f"{limits.lower:.4f} to {limits.upper:.4f} mm; {len(beyond)} point(s) "
                     "beyond them.</p>")

    parts.append("<h2>Calibration history</h2>")
    if calibrations:
        chart_svg = calibration_chart(calibrations)
        if chart_svg:
            parts.append(chart_svg)
        parts.append(_table(["time", "calibration", "RMS mm", "frames", "result", "verdict"],
                            [[_when(r.started), r.cycle_id, _mm(r.rms_mm), r.frames,
                              r.result + (f" ({r.fault})" if r.fault else ""), r.verdict]
                             for r in calibrations], frozenset({0, 1, 4, 5})))
    else:
        parts.append("<p>No calibration in the selection.</p>")

    parts.append("<h2>Faults by code</h2>")
    faults = pareto(rows)
    if faults:
        parts.append(pareto_chart(faults))
        parts.append(_table(["fault", "count"], faults, frozenset({0})))
    else:
        parts.append("<p>No faults.</p>")

    parts.append("<h2>Cycle time</h2>")
    durations = _values(cycles, lambda r: r.duration_s)
    if durations:
        d = np.asarray(durations)
        parts.append(duration_chart(durations))
        parts.append(f"<p>{len(d)} cycles: median {np.median(d):.2f} s, 95th percentile "
                     f"{np.percentile(d, 95):.2f} s, max {d.max():.2f} s.</p>")
    else:
        parts.append("<p>No cycle recorded its time.</p>")

    unverified = [r for r in rows if r.verdict is not Verdict.VERIFIED]
    parts.append(f"<h2>Cycles not verified ({len(unverified)})</h2>")
    if unverified:
        parts.append(_table(
            ["time", "cycle", "valve", "verdict", "fails the audit", "result", "reason"],
            [[_when(r.started), r.cycle_id,
              "CAL" if r.kind == "calibration" else (r.valve_code or "-"), r.verdict,
              "yes" if r.verdict in FAILING else "no",
              r.result + (f" ({r.fault})" if r.fault else ""), r.detail]
             for r in unverified], frozenset({0, 1, 3, 4, 5, 6})))
    else:
        parts.append("<p>Every cycle verified.</p>")
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{_e(title)}</title><style>{_STYLE}</style></head><body>\n"
            + "\n".join(parts) + "\n</body></html>\n")
