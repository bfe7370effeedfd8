"""Start and stop what `[live]` and `[metrics]` enable, as one thing for the runtime.

`Metrics` always exists (its updates cost a counter increment, so the runtime calls
them without asking whether anybody scrapes); the servers exist only when enabled.
"""

from __future__ import annotations

from dataclasses import dataclass

from cellctl.config import CellConfig
from cellctl.live.server import LiveServer
from cellctl.metrics import Metrics, MetricsServer


@dataclass
class Endpoints:
    metrics: Metrics
    live: LiveServer | None = None
    metrics_server: MetricsServer | None = None

    def close(self) -> None:
        if self.metrics_server is not None:
            self.metrics_server.close()
        if self.live is not None:
            self.live.close()


def start_endpoints(config: CellConfig, metrics: Metrics | None = None) -> Endpoints:
    """Start the enabled endpoints (serving `metrics`, a new one if None); ListenError
    (naming the key) if one cannot listen, and then none is left running."""
    endpoints = Endpoints(Metrics() if metrics is None else metrics)
    try:
        if config.metrics.enabled:
            endpoints.metrics_server = MetricsServer(endpoints.metrics, config.metrics)
            endpoints.metrics_server.start()
        if config.live.enabled:
            endpoints.live = LiveServer(config.live, name=f"cellctl {config.cell.name}")
            endpoints.live.start()
    except BaseException:
        endpoints.close()
        raise
    return endpoints
