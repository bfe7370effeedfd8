"""`cellctl demo` as a user runs it: from a non-editable install, and stopped by a signal."""

from __future__ import annotations

import json
import re
import shutil
import signal
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest
from live_helpers import FoxgloveClient

from cellctl.record import schemas

ROOT = Path(__file__).resolve().parent.parent


def _tracked_tree(target: Path) -> None:
    """The repository's tracked files (symlinks kept), as a checkout would hold them."""
    files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True,
                           check=True).stdout.decode().split("\0")
    for name in filter(None, files):
        src, dst = ROOT / name, target / name
        dst.parent.mkdir(parents=True, exist_ok=True)
        if src.is_symlink():
            dst.symlink_to(src.readlink())
        elif src.is_file():
            shutil.copy2(src, dst)


@pytest.mark.slow
def test_demo_runs_from_a_non_editable_install(tmp_path: Path) -> None:
    """`pip install .` as docs/service.md does, then `cellctl demo`: the reference cell
    comes from the package, not from a source tree next to it."""
    source, venv, work = tmp_path / "src", tmp_path / "venv", tmp_path / "work"
    _tracked_tree(source)
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    site = venv / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}"
    # the dependencies come from this venv (offline, fast); cellctl itself does not:
    # a .pth line adds the directory without running its editable-install hook
    (site / "site-packages" / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    python = venv / "bin" / "python"
    subprocess.run([str(python), "-m", "pip", "install", "-q", "--no-deps", str(source)],
                   check=True, capture_output=True)
    shutil.rmtree(source)  # nothing may be read from the checkout any more
    work.mkdir()
    where = subprocess.run([str(python), "-c", "import cellctl; print(cellctl.__file__)"],
                           cwd=work, capture_output=True, text=True, check=True).stdout
    assert where.startswith(str(venv)), where
    done = subprocess.run([str(venv / "bin" / "cellctl"), "demo", "--cycles", "1"], cwd=work,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "demo OK" in done.stdout and "Traceback" not in done.stderr


def _cellctl(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "cellctl.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=60)


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_the_demo_cleanly_with_the_recording_closed(
        tmp_path: Path, sig: signal.Signals) -> None:
    logs = tmp_path / "logs"
    proc = subprocess.Popen([sys.executable, "-m", "cellctl.cli", "demo", "--cycles", "200",
                             "--logs", str(logs)], cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        for line in proc.stdout:  # well into the cycles: the recording has data
            if "cycle 1/200: home" in line:
                break
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 128 + int(sig), err
    assert f"stopped by {sig.name}" in err and "the recording is closed" in err
    assert "Traceback" not in out + err
    (recording,) = logs.glob("*.mcap")
    info = _cellctl("info", str(recording), cwd=tmp_path)
    assert info.returncode == 0, info.stderr
    assert "indexed (closed by the recorder)" in info.stdout


def test_demo_refuses_a_logs_path_it_cannot_use_before_starting(tmp_path: Path) -> None:
    a_file = tmp_path / "a-file"
    a_file.write_text("x")
    for logs, says in ((a_file, "is a file"), (Path("/proc/nope"), "cannot create")):
        done = _cellctl("demo", "--logs", str(logs), cwd=tmp_path)
        assert done.returncode == 2 and says in done.stderr and done.stdout == ""
        assert "Traceback" not in done.stderr


@pytest.mark.slow
def test_demo_live_serves_the_view_during_and_after_the_demo_until_ctrl_c(
        tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    proc = subprocess.Popen([sys.executable, "-m", "cellctl.cli", "demo", "--cycles", "1",
                             "--live", "--live-port", "0", "--logs", str(logs)], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        announced = next(line for line in proc.stdout if line.startswith("live view: "))
        url, layout = re.fullmatch(r"live view: (ws://\S+) .*layout: (\S+) .*\n",
                                   announced).groups()  # type: ignore[union-attr]
        assert json.loads(Path(layout).read_text())["content"], "a Foxglove layout"
        next(line for line in proc.stdout if "live view stays up" in line)
        assert proc.poll() is None, "the demo waits for Ctrl-C"
        viewer = FoxgloveClient(int(url.rsplit(":", 1)[1]))  # after the demo: still served
        try:
            viewer.subscribe(schemas.CYCLE)  # latched: the demo's cycle, at once
            topic, _, summary = next(viewer.messages(timeout=10))
            assert topic == schemas.CYCLE and summary["result"] == "ok"
        finally:
            viewer.close()
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert "demo OK" in out and "Traceback" not in out + err
