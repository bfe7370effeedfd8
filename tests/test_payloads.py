"""The typed messages of every topic: one shape for the writer, the reader and the schemas."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, NotRequired, get_origin, get_type_hints

import numpy as np
import pytest
from synthetic import SyntheticCell, example_config

from cellctl.record import Recorder, RunMetadata, payloads, schemas
from cellctl.record.reader import RecordingReader
from cellctl.transform import Oat

TYPES: dict[str, Any] = {
    schemas.TRANSITION: payloads.Transition, schemas.PLC_IN: payloads.PlcValues,
    schemas.PLC_OUT: payloads.PlcValues, schemas.MOCAP: payloads.MocapFrame,
    schemas.SOLUTION: payloads.Solution, schemas.CALIBRATION: payloads.CalibrationEvent,
    schemas.ROBOT_LINES: payloads.RobotLine, schemas.ROBOT_MOTION: payloads.Motion,
    schemas.FAULT: payloads.Fault, schemas.CYCLE: payloads.CycleSummary,
    schemas.RECIPES: payloads.RecipeTable, schemas.ROBOT_LINK: payloads.RobotLink,
    schemas.DRIFT: payloads.ClosedLoopCheck, schemas.VERIFICATION: payloads.ClosedLoopCheck,
    schemas.CORRECTION: payloads.ClosedLoopCheck}


def test_every_cellctl_topic_has_a_codec_and_only_the_foxglove_views_have_none() -> None:
    assert set(payloads.CODECS) == set(TYPES)
    assert {t.name for t in schemas.TOPICS} - set(payloads.CODECS) == {
        schemas.LOG, schemas.TF, schemas.MARKERS}
    assert all(codec.topic == topic for topic, codec in payloads.CODECS.items())


@pytest.mark.parametrize("topic", sorted(TYPES))
def test_the_type_and_the_json_schema_name_the_same_fields(topic: str) -> None:
    schema = schemas.TOPIC_BY_NAME[topic].schema
    fields = get_type_hints(TYPES[topic], include_extras=True)
    assert set(schema["properties"]) == set(fields)
    assert set(schema.get("required", ())) == {
        name for name, hint in fields.items() if get_origin(hint) is not NotRequired}


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    config = example_config()
    metadata = RunMetadata.for_run(config.config_text, config.recipes_json())
    with Recorder(tmp_path_factory.mktemp("payloads"), metadata) as recorder:
        cell = SyntheticCell(recorder, config)
        cell.calibrate()
        for code, outcome in [(101, "ok"), (102, "markers"), (103, "limits"), (104, "estop")]:
            cell.cycle(code, outcome)  # type: ignore[arg-type]
        recorder.plc("out", {"state": 2, "status": 1})
        recorder.set_recipes(config.recipes_json(), "new-sha", "old-sha", None)
        for kind in ("drift", "verification", "correction"):  # a closed-loop cell's
            recorder.closed_loop("c1", kind, {"position_mm": 0.2})  # type: ignore[arg-type]
    assert recorder.path is not None
    return recorder.path


def test_what_the_recorder_writes_its_codec_decodes(recording: Path) -> None:
    seen: set[str] = set()
    for msg in RecordingReader(recording, topics=set(payloads.CODECS)):
        decoded = payloads.CODECS[msg.topic].decode(msg.data)
        assert isinstance(decoded, dict)
        seen.add(msg.topic)
    assert seen == set(payloads.CODECS)


def test_encode_then_decode_gives_the_message_back() -> None:
    frame: payloads.MocapFrame = {
        "cycle_id": "c1", "window": "measure", "frame": 3, "t_source": 0.5, "t_receive": 1.0,
        "markers": np.array([[1.0, np.nan, 3.0], [4.0, 5.0, 6.0]])}
    back = payloads.MOCAP.decode(payloads.MOCAP.encode(frame))
    assert back["markers"].shape == (2, 3) and np.isnan(back["markers"][0, 1])
    np.testing.assert_array_equal(back["markers"], frame["markers"])
    assert {k: v for k, v in back.items() if k != "markers"} == {
        k: v for k, v in frame.items() if k != "markers"}
    summary: payloads.CycleSummary = {
        "cycle_id": "c1", "result": "fault", "valve_code": 101, "started": 1.5,
        "ended": "2026-01-01T00:00:00+00:00", "phases": {"measure": 0.1},
        "fault": {"code": 8, "name": "MARKERS_INVALID", "reason": "two markers"},
        "motion": payloads.oat_dict(Oat(1.0, 2.0, 3.0, 4.0, 5.0, 6.0)), "duration_s": 0.2}
    assert payloads.CYCLE.decode(payloads.CYCLE.encode(summary)) == summary
    bare: payloads.CycleSummary = {"cycle_id": "c2", "result": "ok"}
    assert payloads.CYCLE.decode(payloads.CYCLE.encode(bare)) == bare
    # what the runtime records for a cycle aborted by a shutdown
    aborted: payloads.CycleSummary = {"cycle_id": "c3", "result": "aborted",
                                      "fault": {"reason": "cellctl shut down"}}
    assert payloads.CYCLE.decode(payloads.CYCLE.encode(aborted)) == aborted


@pytest.mark.parametrize(("codec", "data", "message"), [
    (payloads.TRANSITION, b'{"cycle_id":"c1","source":"A","dest":"B"}',
     "field 'trigger' is missing, not string"),
    (payloads.TRANSITION, b'{"cycle_id":7,"source":"A","dest":"B","trigger":"start"}',
     "field 'cycle_id' is a integer, not string or null"),
    (payloads.ROBOT_MOTION, b'{"cycle_id":null,"kind":"jump","oat":null,"seq":1}',
     "field 'kind' is 'jump', not one of home, move, stop"),
    (payloads.ROBOT_MOTION, b'{"cycle_id":null,"kind":"move","oat":{"x":1},"seq":1}',
     "field 'oat' is not a pose"),
    (payloads.CYCLE, b'{"cycle_id":"c1","result":"ok","valve_code":true}',
     "field 'valve_code' is a boolean, not integer or null"),
    (payloads.CYCLE, b'{"cycle_id":"c1","result":"ok","phases":{"move":"long"}}',
     "field 'phases' holds a value that is not a number"),
    (payloads.CYCLE, b'{"cycle_id":"c1","result":"fault","fault":{"name":"ESTOP"}}',
     "field 'reason' is missing"),
    (payloads.CYCLE, b'{"cycle_id":"c1","result":"fault","fault":{"reason":"x","code":"1"}}',
     "field 'code' is '1', not integer"),
    (payloads.MOCAP, b'{"cycle_id":"c1","window":"measure","frame":1,"t_source":0,'
                     b'"t_receive":0,"markers":[[1,2]]}', "markers of shape (1, 2)"),
    (payloads.SOLUTION, b'[1, 2]', "not a JSON object"),
    (payloads.FAULT, b'{"cycle_id": "c1", "code": 1', ""),  # not JSON: the parser's words
])
def test_a_message_not_of_its_topic_s_shape_is_refused_naming_the_field(
        codec: payloads.Codec[Any], data: bytes, message: str) -> None:
    with pytest.raises(ValueError, match=re.escape(message) if message else None):
        codec.decode(data)


def test_a_pose_is_six_numbers() -> None:
    assert payloads.oat_dict(Oat(1, 2, 3, 4, 5, 6)) == dict(zip("xyzoat", [1.0, 2.0, 3.0, 4.0,
                                                                             5.0, 6.0],
                                                                  strict=True))
    assert payloads.oat_dict({k: 1 for k in "xyzoat"}) == dict.fromkeys("xyzoat", 1.0)
    assert payloads.oat_dict(None) is None
    with pytest.raises(ValueError, match="6 numbers"):
        payloads.oat_dict([1.0, 2.0])
