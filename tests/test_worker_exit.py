"""Spawned workers end with their parent: a parent killed with SIGKILL leaves no worker behind
(``cueflow_rt.worker_exit``, used by the evaluation and corpus-generation pools)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

# A parent that starts a spawn pool whose worker runs the given initializer, prints the worker's
# pid, then waits to be killed; the worker sleeps in a task far longer than the test.
PARENT = """
import os, sys, time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

def pid():
    return os.getpid()

def sleep():
    time.sleep(600)

if __name__ == "__main__":
    watch = sys.argv[1] == "watch"
    init = None
    if watch:
        from cueflow_rt.worker_exit import exit_with_parent
        init = exit_with_parent
    pool = ProcessPoolExecutor(1, mp_context=get_context("spawn"), initializer=init)
    print(pool.submit(pid).result(), flush=True)
    pool.submit(sleep)
    time.sleep(600)
"""


def _alive(pid: int) -> bool:
    """Running or sleeping; a zombie (exited, not yet reaped by whoever adopted it) is not."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")


def _orphaned_worker(tmp_path: Path, mode: str) -> int:
    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    parent = subprocess.Popen(
        [sys.executable, str(script), mode], stdout=subprocess.PIPE, text=True
    )
    assert parent.stdout is not None
    worker = int(parent.stdout.readline())
    assert _alive(worker)
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    return worker


def _gone_within(pid: int, seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if not _alive(pid):
            return True
        time.sleep(0.1)
    return False


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux's /proc")
def test_a_worker_ends_when_its_parent_is_killed(tmp_path: Path) -> None:
    worker = _orphaned_worker(tmp_path, "watch")
    assert _gone_within(worker, 20.0)


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux's /proc")
def test_without_the_watch_the_orphan_lives_on(tmp_path: Path) -> None:
    # The control: what the watch prevents does happen without it.
    worker = _orphaned_worker(tmp_path, "plain")
    try:
        assert not _gone_within(worker, 2.0)
    finally:
        os.kill(worker, signal.SIGKILL)
