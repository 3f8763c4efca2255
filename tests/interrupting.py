"""A real ``eat-deploy`` child interrupted by a signal once it is under way (the long-job resume tests)."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable

CLI = [sys.executable, "-m", "eat_deploy.cli"]


def interrupt_when(args: list[str], ready: Callable[[str], bool], sig: int, timeout: float = 120.0):
    """Start ``eat-deploy ARGS``; once ``ready(stderr so far)`` is true, send ``sig``; its (rc, stdout, stderr)."""
    env = dict(os.environ, TERM="dumb", PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([*CLI, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    err: list[str] = []
    reader = threading.Thread(target=lambda: err.extend(iter(proc.stderr.readline, "")), daemon=True)
    reader.start()
    end = time.monotonic() + timeout
    try:
        while not ready("".join(err)):
            assert proc.poll() is None, f"exited {proc.returncode} before it was interrupted: {''.join(err)}"
            assert time.monotonic() < end, f"not under way within {timeout:g} s: {''.join(err)}"
            time.sleep(0.05)
        proc.send_signal(sig)
        out = proc.stdout.read()
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    reader.join(5)
    return proc.returncode, out, "".join(err)
