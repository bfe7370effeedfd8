"""The runtime's monitoring: the live view and the metrics, fed from the running cell.

Built whole in `CellRuntime.__init__` (no I/O); `start()` listens (ListenError names the
config key) and says where each figure read at scrape time comes from; `close()` after
the recording has closed. The recorder's tap (`tap`, on its writer thread) hands the live
view every message it writes, so the view shows what the recording holds. The metrics'
event counts come from the journal (cellctl.runtime.journal), which sees every run,
transition and fault. Between windows the mocap source reads lazily; `idle_markers`
shows the newest frame it has, while a client subscribes to /markers, and asks for none.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable

import structlog

from cellctl.config import CellConfig
from cellctl.contract import State
from cellctl.io.mocap import MocapSource
from cellctl.io.plc_modbus import PlcClient
from cellctl.io.robot import RobotClient
from cellctl.live.endpoints import Endpoints, start_endpoints
from cellctl.metrics import (
    Metrics,
    RecorderFigures,
    Sources,
    live_figures,
    mocap_figures,
    plc_figures,
    robot_figures,
)
from cellctl.record import Recorder, foxglove, schemas
from cellctl.record.payloads import encode

log = structlog.get_logger()

#: how often the idle marker task looks whether a client subscribes to /markers (a
#: subscriber sees the first frame within this long; an attribute read, no I/O)
IDLE_LOOK_PERIOD = 0.25
#: the live view's entity for marker frames between windows: the measure window's, so
#: the 3D panel shows one set of markers that moves
IDLE_MARKERS_ENTITY = "measure"


class Monitoring:
    """The live view and the metrics of one runtime."""

    def __init__(self, cfg: CellConfig) -> None:
        self.cfg = cfg
        self.metrics = Metrics()
        self.endpoints: Endpoints | None = None

    @property
    def tap(self) -> Callable[[str, int, bytes], None] | None:
        """The recorder's `on_message`: the live view's publish, None when it is off (the
        recorder then pays nothing)."""
        return self._publish if self.cfg.live.enabled else None

    def _publish(self, topic: str, t_ns: int, data: bytes) -> None:
        live = self.endpoints.live if self.endpoints is not None else None
        if live is not None:
            live.publish(topic, t_ns, data)

    def start(self, state: State, *, plc: PlcClient, robot: RobotClient, mocap: MocapSource,
              recorder: Recorder) -> None:
        """Listen on the enabled endpoints (ListenError, naming the key, if one cannot);
        `state`: the machine's state before its first transition."""
        self.endpoints = endpoints = start_endpoints(self.cfg, self.metrics)
        self.metrics.set_state(state)
        live = endpoints.live
        self.metrics.watch(Sources(
            plc=lambda: plc_figures(plc), robot=lambda: robot_figures(robot),
            mocap=lambda: mocap_figures(mocap),
            recorder=lambda: RecorderFigures(recorder.queue_depth, recorder.stats.dropped,
                                             recorder.bytes_written),
            live=None if live is None else (lambda: live_figures(live))))

    def close(self) -> None:
        if self.endpoints is not None:
            self.endpoints.close()

    async def idle_markers(self, mocap: MocapSource, window_open: Callable[[], bool]) -> None:
        """Between windows, while a client subscribes to /markers, the newest frame the
        mocap source has (`latest`: it asks for none, so the source keeps reading lazily,
        4 times a second) at most at the capped rate, for the live view only (never
        recorded). A failure here is the view's, never a fault of the cell: logged."""
        live = self.endpoints.live if self.endpoints is not None else None
        if live is None:
            await asyncio.Event().wait()  # a runtime task lives until stop()
            return
        period = 1.0 / self.cfg.live.markers_hz
        shown: int | None = None  # the frame number last published
        watched = False
        while True:
            await asyncio.sleep(period if watched else IDLE_LOOK_PERIOD)
            watched = not window_open() and live.wants(schemas.MARKERS)
            frame = mocap.latest if watched else None
            if frame is None or frame.frame == shown:
                continue
            shown = frame.frame
            try:
                t_ns = time.time_ns()
                live.publish(schemas.MARKERS, t_ns, encode(foxglove.scene_update(
                    t_ns, IDLE_MARKERS_ENTITY, frame.markers.tolist(), "idle")))
            except Exception:
                log.exception("live_idle_markers_failed")
