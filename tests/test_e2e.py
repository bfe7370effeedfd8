"""`cellctl run` and `cellctl demo` as processes, against the simulators on loopback:
config refusal, systemd notify, SIGTERM mid-motion, kill -9 mid-cycle and the restart."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
from collections.abc import AsyncIterator
from pathlib import Path

import numpy as np
import pytest

from cellctl.calibration_store import CALIBRATION_FILE
from cellctl.config import CellConfig, example_config_path, layout_warnings, load_config
from cellctl.contract import Command, StatusBit
from cellctl.demo import Operator, Sims
from cellctl.record import schemas
from cellctl.record.reader import RecordingReader
from cellctl.states import State
from cellctl.transform import Transform

pytestmark = pytest.mark.slow

CELLCTL = [sys.executable, "-m", "cellctl.cli"]
RECIPE = 103


@pytest.fixture
def example() -> CellConfig:
    return load_config(example_config_path())


@pytest.fixture
async def sims(example: CellConfig) -> AsyncIterator[Sims]:
    s = await Sims.start(example, speed_scale=5.0, rate_hz=200.0)
    yield s
    await s.stop()


def write_config(sims: Sims, path: Path, state: Path | str, logs: Path | str) -> Path:
    text = example_config_path().read_text(encoding="utf-8")
    path.write_text(sims.config_text(text, Path(state), Path(logs)), encoding="utf-8")
    return path


def start_run(config: Path, log: Path,
              env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
    return subprocess.Popen([*CELLCTL, "run", "--config", str(config)],
                            stdout=log.open("wb"), stderr=subprocess.STDOUT,
                            env={**os.environ, **(env or {})})


def operator(sims: Sims, cfg: CellConfig) -> Operator:
    return Operator(sims, cfg, np.random.default_rng(1), say=lambda _: None)


async def begin_cycle(op: Operator) -> None:
    await op.ready(timeout=30)
    op.place_casting(op.cfg.recipes[RECIPE])
    op.sims.plc.set_valve_code(RECIPE)
    await op.sims.plc.command(Command.START)
    await op.in_state(State.Moving)
    await asyncio.sleep(0.1)


async def exited(proc: subprocess.Popen[bytes], timeout: float = 20.0) -> int:
    async with asyncio.timeout(timeout):
        while proc.poll() is None:
            await asyncio.sleep(0.02)
    return proc.returncode


def test_invalid_config_is_refused_with_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "cell.toml"
    text = example_config_path().read_text(encoding="utf-8")
    bad.write_text(text.replace("poll_period = 0.02", "poll_period = -1")
                   .replace("[robot]", "[robot]\nsped = 3"), encoding="utf-8")
    done = subprocess.run([*CELLCTL, "run", "--config", str(bad)], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 2
    assert "plc.poll_period" in done.stderr and "robot.sped" in done.stderr
    assert "refusing to start" in done.stderr


async def test_sigterm_mid_motion_stops_robot_closes_recording_and_notifies(
        sims: Sims, example: CellConfig, tmp_path: Path) -> None:
    notify = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(notify))
    sock.setblocking(False)
    config = write_config(sims, tmp_path / "cell.toml", "state", "logs")  # relative dirs
    env = {"NOTIFY_SOCKET": str(notify), "WATCHDOG_USEC": "400000",
           "STATE_DIRECTORY": str(tmp_path / "sd"), "LOGS_DIRECTORY": str(tmp_path / "ld")}
    messages: list[str] = []

    async def listen() -> None:  # drain as systemd would: a unix datagram queue is short
        loop = asyncio.get_running_loop()
        while True:
            messages.append((await loop.sock_recv(sock, 4096)).decode())

    listener = asyncio.create_task(listen())
    proc = start_run(config, tmp_path / "run.log", env)
    try:
        op = operator(sims, example)
        await op.calibrate()
        assert (tmp_path / "sd" / "state" / CALIBRATION_FILE).is_file()
        await begin_cycle(op)
        proc.send_signal(signal.SIGTERM)
        assert await exited(proc) == 0
    finally:
        proc.kill()
    move_t = max(t for t, ln in sims.robot.received if ln.startswith("MOVE "))
    assert any(t > move_t for t, ln in sims.robot.received if ln.startswith("STOP "))
    assert not sims.robot.moving
    await asyncio.sleep(0.05)
    listener.cancel()
    sock.close()
    ready = next(i for i, m in enumerate(messages) if "READY=1" in m)
    assert any("WATCHDOG=1" in m for m in messages[ready:])
    assert not any("WATCHDOG=1" in m for m in messages[:ready])
    assert any(m.startswith("STATUS=Moving") for m in messages)
    assert "STOPPING=1" in messages[-1]
    [recording] = sorted((tmp_path / "ld" / "logs").glob("*.mcap"))
    reader = RecordingReader(recording, topics=[schemas.CYCLE])
    summaries = [m.json() for m in reader]
    assert reader.report.closed and not reader.report.damaged
    assert [s["result"] for s in summaries] == ["aborted"]
    # the config's layout warnings are logged once at start-up, naming the file
    lines = [json.loads(line) for line in (tmp_path / "run.log").read_text().splitlines()
             if line.startswith("{")]  # fmt: skip
    warned = [ln for ln in lines if ln.get("event") == "config_warning"]
    assert warned  # the reference cell's symmetric layouts are warned of
    assert sorted(ln["warning"] for ln in warned) == sorted(layout_warnings(load_config(config)))
    assert {ln["path"] for ln in warned} == {str(config)}


async def test_kill_9_mid_cycle_then_restart_waits_for_reset(
        sims: Sims, example: CellConfig, tmp_path: Path) -> None:
    config = write_config(sims, tmp_path / "cell.toml", tmp_path / "state", tmp_path / "logs")
    op = operator(sims, example)
    first = start_run(config, tmp_path / "run1.log")
    try:
        await op.calibrate()
        await begin_cycle(op)
        first.send_signal(signal.SIGKILL)
        assert await exited(first) == -signal.SIGKILL
    finally:
        first.kill()
    await asyncio.sleep(0.2)
    assert not sims.robot.moving  # the robot holds when its client goes away
    stopped_at = sims.robot.pose
    assert Transform.identity().distance_to(stopped_at)[0] > 5.0
    sent_before = len(sims.robot.received)
    second = start_run(config, tmp_path / "run2.log")
    try:
        block = await op.until(lambda b: b.state == State.Fault and b.fault_code == 99,
                               "INTERNAL fault after restart", timeout=30)
        assert block.status & StatusBit.CALIBRATED  # the calibration survived the crash
        await op.controller_alive()
        await asyncio.sleep(0.3)
        after = [ln for _, ln in sims.robot.received[sent_before:]]
        assert after and not [ln for ln in after if ln.startswith(("MOVE", "HOME"))]
        await sims.plc.command(Command.START)  # refused: still in Fault, nothing moves
        await asyncio.sleep(0.2)
        assert sims.plc.status().state == State.Fault
        assert not [ln for _, ln in sims.robot.received[sent_before:] if ln.startswith("MOVE")]
        await sims.plc.command(Command.RESET)
        await op.until(lambda b: bool(b.status & StatusBit.READY), "READY after RESET")
        homes = [ln for _, ln in sims.robot.received[sent_before:] if ln.startswith("HOME")]
        assert len(homes) == 1
        assert Transform.identity().distance_to(sims.robot.pose)[0] < 0.01
        second.send_signal(signal.SIGTERM)
        assert await exited(second) == 0
    finally:
        second.kill()
    # the killed run's recording is readable up to the crash
    files = sorted((tmp_path / "logs").glob("*.mcap"))
    assert len(files) == 2
    reader = RecordingReader(files[0], topics=[schemas.FAULT])
    list(reader)
    assert not reader.report.closed and not reader.report.damaged


@pytest.mark.parametrize("fault", [None, "estop", "robot-error", "lost-markers", "drift",
                                   "open-loop"])
def test_demo_command(fault: str | None, tmp_path: Path) -> None:
    """The closed-loop reference cell (tool markers, honest robot), or `--open-loop`."""
    args = [*CELLCTL, "demo", "--cycles", "2", "--logs", str(tmp_path)]
    if fault == "open-loop":
        args.append("--open-loop")
    elif fault:
        args += ["--fault", fault]
    done = subprocess.run(args, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    out = done.stdout
    assert "demo OK" in out and "cycle 2/2" in out
    table = [ln for ln in out.splitlines() if ln.startswith(("    1 ", "    2 "))]
    assert len(table) == 2
    if fault and fault != "open-loop":
        assert "injected" in table[1] and "recovered" in table[1]
        assert "FAULT: state Fault (9), fault " in out and "RESET" in out
        if fault == "robot-error":  # the fault's name and the robot's own reason
            assert "fault ROBOT_ERROR (5), robot said ERR 17 joint 3 soft limit" in out
        if fault == "drift":  # before any motion; then calibrated again
            assert "fault CALIBRATION_DRIFT (15)" in out and "no MOVE was sent" in out
    else:
        assert all(ln.rstrip().endswith("ok") for ln in table)
    # closed loop: the error after the first move and after the corrections, the drift
    assert ("error after the first move" in out) == (fault != "open-loop")
    assert ("Verifying" in out or "verifying" in out) == (fault != "open-loop")
    assert list(tmp_path.glob("*.mcap"))
