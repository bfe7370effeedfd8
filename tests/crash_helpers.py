"""A recorder killed with SIGKILL in the middle of a cycle, as a power cut or kill -9
leaves it: a child process records synthetic cycles and is killed during the weld of
its `weld`-th cycle. The tests import it as `crash_helpers` (pytest puts tests/ on the
path)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

_CHILD = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    sys.path.insert(0, sys.argv[2])  # tests/, for the synthetic cell
    from cellctl.record import Recorder, RunMetadata
    from synthetic import SyntheticCell, example_config
    config = example_config()
    key = Path(sys.argv[4]) if len(sys.argv) > 4 else None
    recorder = Recorder(Path(sys.argv[1]), RunMetadata.for_run(config.config_text,
                        config.recipes_json()), signing_key=key)
    recorder.start()
    cell = SyntheticCell(recorder, config)
    cell.calibrate()
    def weld():
        print("weld", cell.cycles, flush=True)
        time.sleep(0.2)
    while True:
        cell.cycle(int(sys.argv[3]), during_weld=weld)
""")


def kill_9_during_weld(tmp_path: Path, log_dir: Path, weld: int, valve_code: int,
                       signing_key: Path | None = None) -> int:
    """Record into `log_dir` (a calibration, then cycles of `valve_code`) in a child
    process, SIGKILLed once its `weld`-th cycle is welding; its return code."""
    script = tmp_path / "child.py"
    script.write_text(_CHILD)
    argv = [sys.executable, str(script), str(log_dir), str(Path(__file__).resolve().parent),
            str(valve_code)] + ([str(signing_key)] if signing_key is not None else [])
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    watchdog = threading.Timer(60.0, proc.kill)  # never hang the suite
    watchdog.start()
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            if line.split() == ["weld", str(weld)]:
                os.kill(proc.pid, signal.SIGKILL)
                break
        return proc.wait(timeout=30)
    finally:
        watchdog.cancel()
        proc.kill()
