"""The Foxglove layout of the cell, built with foxglove-sdk's typed layout models.

docs/foxglove/cellctl.json is this layout's output (tests/test_live.py checks they are
the same); it works on the live view and on a recording alike, since both carry the same
topics. Regenerate with `python -m cellctl.live.layout > docs/foxglove/cellctl.json`.
"""

from __future__ import annotations

import json

import foxglove.layouts as fl

from cellctl.record import foxglove as frames
from cellctl.record import schemas

#: message paths the panels plot, by topic (the topic is the part before the first '.')
STATE = f"{schemas.TRANSITION}.dest"
FAULT_NAME = f"{schemas.FAULT}.name"
RESIDUAL_MM = f"{schemas.SOLUTION}.solution.casting.rms_mm"
#: the closed loop (issue 12): the achieved error in the cycle summary, each drift look
ACHIEVED_ERROR_MM = f"{schemas.CYCLE}.closed_loop.achieved_mm"
DRIFT_MM = f"{schemas.DRIFT}.check.translation_mm"
PATHS = (STATE, FAULT_NAME, RESIDUAL_MM, ACHIEVED_ERROR_MM, DRIFT_MM)


def _three_d() -> fl.ThreeDeePanel:
    """The cell in the camera frame: home, the valve, the targets, and the marker balls."""
    shown = fl.BaseRendererLayerSettingsTransform(visible=True)
    return fl.ThreeDeePanel(title="cell (camera frame)", config=fl.ThreeDeeConfig(
        follow_tf=frames.CAMERA, fixed_frame=frames.CAMERA,
        camera_state=fl.ThreeDeeCameraState(distance=4.0, phi=60.0, target=(0.0, 0.0, 0.0),
                                            perspective=True),
        scene=fl.BaseRendererSceneSettings(transforms=fl.BaseRendererTransforms(
            show_label=True, axis_size=0.1, label_size=0.05)),
        transforms={f"frame:{name}": shown for name in (
            frames.CAMERA, frames.HOME, frames.VALVE, frames.TOOL_TARGET,
            frames.PLATE_TARGET)},
        topics={schemas.MARKERS: fl.BaseRendererSceneUpdateTopicSettings(visible=True)},
    ))


def _state() -> fl.SplitContainer:
    indicator = fl.IndicatorPanel(title="state", config=fl.IndicatorConfig(
        path=STATE, style="background", fallback_color="#2e7d32",
        rules=[fl.IndicatorRule(raw_value="Fault", operator="=", color="#c62828",
                                label="FAULT")]))
    history = fl.StateTransitionsPanel(title="state and faults", config=fl.StateTransitionsConfig(
        paths=[fl.StateTransitionsSeries(value=STATE, label="state"),
               fl.StateTransitionsSeries(value=FAULT_NAME, label="fault")]))
    last_fault = fl.RawMessagesPanel(title="last fault", config=fl.RawMessagesConfig(
        topic_path=schemas.FAULT, default_expanded=True))
    return fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=1, content=indicator),
        fl.SplitItem(proportion=2, content=history),
        fl.SplitItem(proportion=2, content=last_fault),
    ])


def _plots() -> fl.SplitContainer:
    error = fl.PlotPanel(title="positioning (mm)", config=fl.PlotConfig(
        y_axis_label="mm", show_legend=True, paths=[
            fl.PlotSeries(value=ACHIEVED_ERROR_MM, label="achieved error"),
            fl.PlotSeries(value=RESIDUAL_MM, label="solve residual (RMS)"),
        ]))
    drift = fl.PlotPanel(title="calibration drift (mm)", config=fl.PlotConfig(
        y_axis_label="mm", show_legend=True,
        paths=[fl.PlotSeries(value=DRIFT_MM, label="drift at home")]))
    return fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=1, content=error),
        fl.SplitItem(proportion=1, content=drift),
    ])


def cell_layout() -> fl.Layout:
    log = fl.LogPanel(title="log", config=fl.LogConfig(topic_to_render=schemas.LOG,
                                                       show_level=True, show_time=True))
    left = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=3, content=_three_d()),
        fl.SplitItem(proportion=1, content=log),
    ])
    right = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=1, content=_state()),
        fl.SplitItem(proportion=1, content=_plots()),
    ])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=left),
        fl.SplitItem(proportion=2, content=right),
    ]))


def layout_json() -> str:
    """The layout file's text (indented, so that a change reads as a diff)."""
    return json.dumps(json.loads(cell_layout().to_json()), indent=2) + "\n"


if __name__ == "__main__":
    print(layout_json(), end="")
