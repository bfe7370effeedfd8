"""Fixtures shared by the driver tests."""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest


@pytest.fixture
def pty_pair(tmp_path: Path) -> Iterator[tuple[str, str]]:
    """Two linked pseudo-terminals (socat): a serial line without hardware."""
    if shutil.which("socat") is None:
        pytest.skip("socat is not installed: cannot make a pty pair")
    a, b = str(tmp_path / "pty-a"), str(tmp_path / "pty-b")
    proc = subprocess.Popen(
        ["socat", "-d", "-d", f"pty,raw,echo=0,link={a}", f"pty,raw,echo=0,link={b}"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 5.0
        while not (os.path.exists(a) and os.path.exists(b)):
            assert time.monotonic() < deadline, "socat made no pty pair within 5 s"
            time.sleep(0.02)
        yield a, b
    finally:
        proc.terminate()
        proc.wait(timeout=5)
