#!/usr/bin/env python3
"""Run a command under the seccomp rules that packaging/cellctl.service asks systemd for.

Why: a dependency that needs writable+executable memory (a JIT) or a filtered
system call would only fail on the cell PC, as a service that never gets READY.
This reads `SystemCallFilter=` and `MemoryDenyWriteExecute=` from the unit,
installs the same filters systemd 252 installs (src/shared/seccomp-util.c; syscall
groups expanded with `systemd-analyze syscall-filter`), then execs the command.
No root needed. Needs libseccomp.so.2 and systemd-analyze (Debian: libseccomp2, systemd).

    python packaging/sandbox_check.py                      # import the runtime stack
    python packaging/sandbox_check.py -- .venv/bin/cellctl demo
"""

from __future__ import annotations

import ctypes
import errno
import os
import subprocess
import sys
from pathlib import Path

UNIT = Path(__file__).with_name("cellctl.service")

#: what `cellctl run` loads and computes, so a W^X or syscall problem shows up here
PROBE = """
import asyncio, numpy as np
import cellctl.config, cellctl.transform, cellctl.logs, cellctl.systemd, cellctl.runtime
import pydantic, pymodbus.framer, serial, structlog, transitions, mcap.writer
import qtm_rt, natnet, zstandard
u, s, vt = np.linalg.svd(np.random.default_rng(0).normal(size=(300, 300)))
async def serve():
    srv = await asyncio.start_server(lambda r, w: w.close(), "127.0.0.1", 0)
    srv.close()
    await srv.wait_closed()
asyncio.run(serve())
# the monitoring endpoints ([live], [metrics]): foxglove-sdk's server threads and listeners
from cellctl.config import LiveConfig, MetricsConfig
from cellctl.live import LiveServer
from cellctl.metrics import Metrics, MetricsServer
live, scrape = LiveServer(LiveConfig(port=0)), MetricsServer(Metrics(), MetricsConfig(port=0))
live.start(), scrape.start()
live.close(), scrape.close()
print("sandbox ok")
"""

ALLOW = 0x7FFF0000  # SCMP_ACT_ALLOW
SCMP_CMP_MASKED_EQ = 7
PROT_WRITE, PROT_EXEC, SHM_EXEC = 0x2, 0x4, 0o100000
PR_SET_NO_NEW_PRIVS = 38


class _ArgCmp(ctypes.Structure):
    _fields_ = [("arg", ctypes.c_uint), ("op", ctypes.c_int),
                ("mask", ctypes.c_uint64), ("value", ctypes.c_uint64)]


def unit_settings(unit: Path) -> dict[str, list[str]]:
    """[Service] assignments of a unit file, every value of a repeated key in order."""
    settings: dict[str, list[str]] = {}
    section = ""
    for raw in unit.read_text(encoding="utf-8").splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("["):
            section = line.strip("[]")
        elif section == "Service" and "=" in line:
            key, value = line.split("=", 1)
            settings.setdefault(key.strip(), []).append(value.strip())
    return settings


def syscall_groups() -> dict[str, list[str]]:
    """systemd's syscall groups (@name -> members, which may be groups themselves)."""
    out = subprocess.run(["systemd-analyze", "syscall-filter"], capture_output=True,
                         text=True, check=True).stdout
    groups: dict[str, list[str]] = {}
    current: list[str] = []
    for line in out.splitlines():
        if line.startswith("@"):
            current = groups.setdefault(line.strip(), [])
        elif line.startswith(" ") and not line.strip().startswith("#") and line.strip():
            current.append(line.strip())
    return groups


def expand(name: str, groups: dict[str, list[str]]) -> set[str]:
    if not name.startswith("@"):
        return {name}
    return set().union(*(expand(member, groups) for member in groups[name]))


def allowed_syscalls(filters: list[str], groups: dict[str, list[str]]) -> set[str]:
    """Allow-list semantics of SystemCallFilter=: @default, then each line adds or (~) removes."""
    if not filters or filters[0].startswith("~"):
        raise SystemExit("sandbox_check: the unit must start SystemCallFilter= with an allow list")
    allowed = expand("@default", groups)
    for entry in filters:
        names = set().union(*(expand(n, groups) for n in entry.lstrip("~").split()))
        allowed = allowed - names if entry.startswith("~") else allowed | names
    return allowed


def install(allowed: set[str], deny_write_execute: bool) -> int:
    """Load the filters into this process (inherited by exec); returns the rule count."""
    lib = ctypes.CDLL("libseccomp.so.2", use_errno=True)
    lib.seccomp_init.restype = ctypes.c_void_p
    lib.seccomp_init.argtypes = [ctypes.c_uint32]
    lib.seccomp_rule_add_array.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_int,
                                           ctypes.c_uint, ctypes.POINTER(_ArgCmp)]
    lib.seccomp_load.argtypes = [ctypes.c_void_p]
    lib.seccomp_syscall_resolve_name.argtypes = [ctypes.c_char_p]
    eperm = 0x00050000 | errno.EPERM  # SCMP_ACT_ERRNO(EPERM), as SystemCallErrorNumber=EPERM
    if ctypes.CDLL(None, use_errno=True).prctl(PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_NO_NEW_PRIVS)")

    def load(default: int, rules: list[tuple[str, int, _ArgCmp | None]]) -> int:
        ctx = lib.seccomp_init(default)
        count = 0
        for name, action, cmp in rules:
            nr = lib.seccomp_syscall_resolve_name(name.encode())
            if nr < 0:
                continue  # not a syscall on this architecture
            arg = ctypes.byref(cmp) if cmp is not None else None
            if lib.seccomp_rule_add_array(ctx, action, nr, 1 if cmp else 0, arg) != 0:
                raise OSError(f"seccomp rule for {name}")
            count += 1
        if lib.seccomp_load(ctx) != 0:
            raise OSError("seccomp_load")
        return count

    count = 0
    if deny_write_execute:  # before the allow list, which filters seccomp() itself
        count += load(ALLOW, [
            ("mmap", eperm, _ArgCmp(2, SCMP_CMP_MASKED_EQ, PROT_EXEC | PROT_WRITE,
                                    PROT_EXEC | PROT_WRITE)),
            ("mprotect", eperm, _ArgCmp(2, SCMP_CMP_MASKED_EQ, PROT_EXEC, PROT_EXEC)),
            ("pkey_mprotect", eperm, _ArgCmp(2, SCMP_CMP_MASKED_EQ, PROT_EXEC, PROT_EXEC)),
            ("shmat", eperm, _ArgCmp(2, SCMP_CMP_MASKED_EQ, SHM_EXEC, SHM_EXEC)),
        ])
    count += load(eperm, [(name, ALLOW, None) for name in sorted(allowed)])
    return count


def main(argv: list[str]) -> int:
    command = argv[argv.index("--") + 1:] if "--" in argv else argv
    command = command or [sys.executable, "-c", PROBE]
    settings = unit_settings(UNIT)
    allowed = allowed_syscalls(settings.get("SystemCallFilter", []), syscall_groups())
    mdwe = settings.get("MemoryDenyWriteExecute", ["no"])[-1] == "yes"
    rules = install(allowed, mdwe)
    print(f"sandbox_check: {rules} seccomp rules from {UNIT.name} "
          f"(MemoryDenyWriteExecute={'yes' if mdwe else 'no'}); exec {command[0]}", flush=True)
    os.execvp(command[0], command)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
