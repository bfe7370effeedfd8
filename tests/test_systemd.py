"""cellctl.systemd over real AF_UNIX datagram sockets; the unit file against systemd's tools."""

from __future__ import annotations

import asyncio
import configparser
import importlib.util
import os
import shutil
import socket
import subprocess
import sys
import uuid
from collections.abc import Callable, Iterator, MutableMapping
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
from structlog.testing import capture_logs

from cellctl.config import CellConfig, load_config
from cellctl.systemd import Notifier, WatchdogFeeder, service_paths, watchdog_interval

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "packaging" / "cellctl.service"
SANDBOX_CHECK = ROOT / "packaging" / "sandbox_check.py"

Notifiers = Callable[..., Notifier]


@pytest.fixture(params=["path", "abstract"])
def notify_socket(
    request: pytest.FixtureRequest, tmp_path: Path
) -> Iterator[tuple[socket.socket, str]]:
    """A bound datagram socket standing in for systemd's, and its NOTIFY_SOCKET address."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    if request.param == "path":
        address = str(tmp_path / "notify")
        sock.bind(address)
    else:
        name = f"cellctl-test-{uuid.uuid4().hex}"
        sock.bind("\0" + name)
        address = "@" + name
    yield sock, address
    sock.close()


@pytest.fixture
def notifiers() -> Iterator[Notifiers]:
    """Makes Notifiers and closes their sockets after the test."""
    made: list[Notifier] = []

    def make(environ: dict[str, str] | None = None) -> Notifier:
        made.append(Notifier(environ))
        return made[-1]

    yield make
    for notifier in made:
        notifier.close()


def recv(sock: socket.socket, timeout: float = 5.0) -> str:
    sock.settimeout(timeout)
    return sock.recv(4096).decode()


def drain(sock: socket.socket) -> list[str]:
    """Every datagram queued right now."""
    sock.setblocking(False)
    messages = []
    try:
        while True:
            messages.append(sock.recv(4096).decode())
    except BlockingIOError:
        return messages


# --- Notifier -----------------------------------------------------------------------------


def test_ready_status_stopping_watchdog_arrive(
    notifiers: Notifiers, notify_socket: tuple[socket.socket, str]
) -> None:
    sock, address = notify_socket
    notifier = notifiers({"NOTIFY_SOCKET": address})
    assert notifier.enabled
    assert notifier.ready("drivers up")
    assert recv(sock) == "READY=1\nSTATUS=drivers up"
    assert notifier.status("Idle, 3 cycles")
    assert recv(sock) == "STATUS=Idle, 3 cycles"
    assert notifier.watchdog()
    assert recv(sock) == "WATCHDOG=1"
    assert notifier.stopping()
    assert recv(sock) == "STOPPING=1"
    notifier.close()
    assert not notifier.enabled


def test_reads_notify_socket_from_environment(
    notifiers: Notifiers,
    notify_socket: tuple[socket.socket, str], monkeypatch: pytest.MonkeyPatch
) -> None:
    sock, address = notify_socket
    monkeypatch.setenv("NOTIFY_SOCKET", address)
    assert notifiers().ready()
    assert recv(sock) == "READY=1"


def test_status_newline_cannot_forge_another_assignment(
    notifiers: Notifiers,
    notify_socket: tuple[socket.socket, str],
) -> None:
    sock, address = notify_socket
    notifiers({"NOTIFY_SOCKET": address}).status("fault: robot\nREADY=1")
    assert recv(sock) == "STATUS=fault: robot READY=1"


def test_without_notify_socket_everything_is_a_no_op(
    notifiers: Notifiers, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    for notifier in (notifiers(), notifiers({})):
        assert not notifier.enabled
        assert not notifier.ready("x")
        assert not notifier.status("x")
        assert not notifier.watchdog()
        assert not notifier.stopping()
        notifier.close()


def test_unsupported_address_is_disabled_and_logged(notifiers: Notifiers) -> None:
    with capture_logs() as logs:
        notifier = notifiers({"NOTIFY_SOCKET": "vsock:2:9999"})
    assert not notifier.enabled
    assert not notifier.ready()
    assert [e["event"] for e in logs] == ["sd_notify_unsupported_address"]


def test_send_failure_is_logged_once_and_recovery_noted(
    notifiers: Notifiers, tmp_path: Path
) -> None:
    address = str(tmp_path / "notify")  # nobody listening yet: systemd gone
    notifier = notifiers({"NOTIFY_SOCKET": address})
    with capture_logs() as logs:
        assert not notifier.ready()
        assert not notifier.watchdog()
        assert not notifier.watchdog()
        assert notifier.dropped == 3
        failed = [e for e in logs if e["event"] == "sd_notify_failed"]
        assert len(failed) == 1 and failed[0]["address"] == address
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
            sock.bind(address)
            assert notifier.status("back")
            assert recv(sock) == "STATUS=back"
    assert next(e for e in logs if e["event"] == "sd_notify_recovered")["dropped"] == 3


# --- watchdog_interval ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("env", "expected"),
    [
        ({}, None),
        ({"WATCHDOG_USEC": "2000000"}, 2.0),
        ({"WATCHDOG_USEC": "500000", "WATCHDOG_PID": str(os.getpid())}, 0.5),
        ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid() + 1)}, None),
        ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "init"}, None),
        ({"WATCHDOG_USEC": "two seconds"}, None),
        ({"WATCHDOG_USEC": "0"}, None),
        ({"WATCHDOG_USEC": "-1"}, None),
    ],
)
def test_watchdog_interval(env: dict[str, str], expected: float | None) -> None:
    assert watchdog_interval(env) == expected


def test_watchdog_interval_reads_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("WATCHDOG_USEC", "3000000")
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    assert watchdog_interval() == 3.0
    monkeypatch.delenv("WATCHDOG_USEC")
    assert watchdog_interval() is None


# --- WatchdogFeeder -------------------------------------------------------------------------


async def wait_for_pings(sock: socket.socket, count: int, timeout: float = 5.0) -> None:
    got: list[str] = []
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while len(got) < count:
        assert loop.time() < deadline, f"only {len(got)} of {count} pings in {timeout} s"
        await asyncio.sleep(0.01)
        got += drain(sock)
    assert set(got) == {"WATCHDOG=1"}


async def wait_for_event(
    logs: list[MutableMapping[str, Any]], event: str, timeout: float = 5.0
) -> None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while not any(e["event"] == event for e in logs):
        assert loop.time() < deadline, f"no {event} logged in {timeout} s"
        await asyncio.sleep(0.01)


async def test_feeder_pings_only_while_the_loop_makes_progress(
    notifiers: Notifiers,
    notify_socket: tuple[socket.socket, str],
) -> None:
    sock, address = notify_socket
    feeder = WatchdogFeeder(notifiers({"NOTIFY_SOCKET": address}), interval=0.1)  # ping per 50 ms
    stuck = asyncio.Event()

    async def poll_loop() -> None:
        while not stuck.is_set():
            feeder.progress()
            await asyncio.sleep(0.005)
        await asyncio.Event().wait()  # hangs on an await, as a dead driver call would

    with capture_logs() as logs:
        pinger = asyncio.create_task(feeder.run())
        loop_task = asyncio.create_task(poll_loop())
        await wait_for_pings(sock, 3)
        stuck.set()
        drain(sock)
        await wait_for_event(logs, "watchdog_withheld")
        await asyncio.sleep(0.5)  # 10 more ping periods without progress
        # at most the one ping earned by progress made just before the stall
        assert len(drain(sock)) <= 1
        withheld = [e for e in logs if e["event"] == "watchdog_withheld"]
        assert len(withheld) == 1 and withheld[0]["log_level"] == "error"  # once, not per period

        loop_task.cancel()
        stuck.clear()
        loop_task = asyncio.create_task(poll_loop())
        await wait_for_pings(sock, 2)
        await wait_for_event(logs, "watchdog_resumed")
        for task in (pinger, loop_task):
            task.cancel()
        await asyncio.gather(pinger, loop_task, return_exceptions=True)


async def test_feeder_without_watchdog_or_socket_returns_at_once(
    notifiers: Notifiers,
    notify_socket: tuple[socket.socket, str],
) -> None:
    _, address = notify_socket
    for feeder in (WatchdogFeeder(notifiers({"NOTIFY_SOCKET": address}), None),
                   WatchdogFeeder(notifiers({}), 1.0)):
        feeder.progress()
        await asyncio.wait_for(feeder.run(), timeout=1.0)


def test_feeder_refuses_a_non_positive_interval(notifiers: Notifiers) -> None:
    with pytest.raises(ValueError, match="watchdog interval"):
        WatchdogFeeder(notifiers({}), 0.0)


# --- service_paths --------------------------------------------------------------------------


def cell_config(tmp_path: Path, state_dir: str, log_dir: str) -> CellConfig:
    path = tmp_path / "etc" / "cell.toml"
    path.parent.mkdir(exist_ok=True)
    path.write_text(f'[cell]\nstate_dir = "{state_dir}"\nlog_dir = "{log_dir}"\n')
    return load_config(path)


def test_relative_dirs_go_under_the_units_directories(tmp_path: Path) -> None:
    cfg = cell_config(tmp_path, "state", "logs")
    env = {"STATE_DIRECTORY": "/var/lib/cellctl:/var/lib/x", "LOGS_DIRECTORY": "/var/log/cellctl"}
    state, logs = service_paths(cfg, env)
    assert (state, logs) == (Path("/var/lib/cellctl/state"), Path("/var/log/cellctl/logs"))
    dot = cell_config(tmp_path, ".", ".")
    assert service_paths(dot, env) == (Path("/var/lib/cellctl"), Path("/var/log/cellctl"))


def test_absolute_dirs_win_and_outside_systemd_the_config_rules(tmp_path: Path) -> None:
    cfg = cell_config(tmp_path, "/srv/cell/state", "logs")
    env = {"STATE_DIRECTORY": "/var/lib/cellctl"}  # no LOGS_DIRECTORY
    assert service_paths(cfg, env) == (Path("/srv/cell/state"), tmp_path / "etc" / "logs")
    assert service_paths(cfg, {}) == (cfg.state_path, cfg.log_path)


# --- the unit file --------------------------------------------------------------------------


def load_sandbox_check() -> ModuleType:
    spec = importlib.util.spec_from_file_location("sandbox_check", SANDBOX_CHECK)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_unit_file_has_the_settings_cellctl_depends_on() -> None:
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str  # type: ignore[assignment,method-assign]  # systemd keys are case-sensitive
    parser.read(UNIT, encoding="utf-8")
    assert parser.sections() == ["Unit", "Service", "Install"]
    service = parser["Service"]
    expected = {
        "Type": "notify",
        "NotifyAccess": "main",
        "ExecStart": "/opt/cellctl/.venv/bin/cellctl run --config /etc/cellctl/cell.toml",
        "WatchdogSec": "2",
        "Restart": "on-failure",
        "KillSignal": "SIGTERM",
        "User": "cellctl",
        "SupplementaryGroups": "dialout",
        "StateDirectory": "cellctl",
        "LogsDirectory": "cellctl",
        "ProtectSystem": "strict",
        "ProtectHome": "yes",
        "PrivateTmp": "yes",
        "NoNewPrivileges": "yes",
        "CapabilityBoundingSet": "",
        "RestrictAddressFamilies": "AF_UNIX AF_INET AF_INET6",
        "MemoryDenyWriteExecute": "yes",
        "LockPersonality": "yes",
        "DevicePolicy": "closed",
        "UMask": "0027",
    }
    assert {key: service.get(key) for key in expected} == expected
    assert float(service["TimeoutStopSec"]) > 0
    assert int(parser["Unit"]["StartLimitBurst"]) > 0
    assert parser["Install"]["WantedBy"] == "multi-user.target"
    repeated = load_sandbox_check().unit_settings(UNIT)
    assert "char-ttyUSB rw" in repeated["DeviceAllow"]
    assert repeated["SystemCallFilter"][0] == "@system-service"
    assert "localhost" in " ".join(repeated["IPAddressAllow"])


needs_systemd_analyze = pytest.mark.skipif(
    shutil.which("systemd-analyze") is None, reason="no systemd-analyze (Debian package: systemd)"
)


@needs_systemd_analyze
def test_systemd_verify_reports_nothing(tmp_path: Path) -> None:
    """Unknown keys or bad values only warn (exit 0), so any output is a failure."""
    cellctl = Path(sys.executable).with_name("cellctl")  # verify wants ExecStart= to exist
    unit = tmp_path / "cellctl.service"
    unit.write_text(UNIT.read_text().replace("/opt/cellctl/.venv/bin/cellctl", str(cellctl)))
    result = subprocess.run(["systemd-analyze", "verify", str(unit)],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and result.stderr == "" and result.stdout == "", result


@needs_systemd_analyze
def test_security_exposure_stays_low() -> None:
    """The exposure the docs report (1.4): fail if hardening regresses past 2.0."""
    result = subprocess.run(
        ["systemd-analyze", "security", "--offline=yes", "--threshold=20", "--no-pager", str(UNIT)],
        capture_output=True, text=True, timeout=60,
    )
    assert result.returncode == 0, result.stdout[-400:]
    assert "Overall exposure level for cellctl.service: 1.4" in result.stdout


def _seccomp_available() -> bool:
    try:
        import ctypes

        ctypes.CDLL("libseccomp.so.2")
    except OSError:
        return False
    return sys.platform == "linux" and shutil.which("systemd-analyze") is not None


needs_seccomp = pytest.mark.skipif(not _seccomp_available(), reason="needs libseccomp2 and systemd")

MMAP_RWX = (
    "import ctypes; libc = ctypes.CDLL(None, use_errno=True); libc.mmap.restype = ctypes.c_void_p;"
    "libc.mmap.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int, ctypes.c_int,"
    " ctypes.c_int, ctypes.c_long];"
    "p = libc.mmap(None, 4096, 7, 0x22, -1, 0);"
    "print('rwx', 'refused' if p == 2**64 - 1 else 'granted')"
)


@needs_seccomp
def test_runtime_stack_runs_under_the_units_seccomp_rules() -> None:
    result = subprocess.run([sys.executable, str(SANDBOX_CHECK)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "MemoryDenyWriteExecute=yes" in result.stdout and "sandbox ok" in result.stdout


@needs_seccomp
def test_sandbox_check_really_denies_write_execute_memory() -> None:
    plain = subprocess.run([sys.executable, "-c", MMAP_RWX], capture_output=True, text=True)
    boxed = subprocess.run(
        [sys.executable, str(SANDBOX_CHECK), "--", sys.executable, "-c", MMAP_RWX],
        capture_output=True, text=True, timeout=60,
    )
    assert "rwx granted" in plain.stdout
    assert "rwx refused" in boxed.stdout, boxed.stderr


@pytest.mark.skipif(shutil.which("systemd-sysusers") is None, reason="no systemd-sysusers")
def test_sysusers_file_creates_the_service_account(tmp_path: Path) -> None:
    (tmp_path / "etc").mkdir()
    sysusers = ROOT / "packaging" / "cellctl.sysusers"
    with sysusers.open("rb") as lines:
        subprocess.run(["systemd-sysusers", f"--root={tmp_path}", "-"], stdin=lines,
                       capture_output=True, check=True, timeout=60)
    account = (tmp_path / "etc" / "passwd").read_text().split(":")
    assert account[0] == "cellctl" and account[5:] == ["/var/lib/cellctl", "/usr/sbin/nologin\n"]
    assert (tmp_path / "etc" / "group").read_text().startswith("cellctl:")
