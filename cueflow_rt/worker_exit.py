"""Worker processes that end with their parent: ``exit_with_parent()``.

Evaluation and corpus generation run their episodes in spawned worker processes. When the parent
dies without shutting its pool down (SIGKILL, SIGTERM without a handler, an out-of-memory kill),
those workers are re-parented and would go on computing episodes nobody collects, holding the
cores a rerun needs. A worker's initializer calls ``exit_with_parent()``: a daemon thread that
notices the parent is gone (the parent pid changes) and ends the worker at once.
"""

from __future__ import annotations

import os
import threading
import time

POLL_S = 0.5  # how often the parent is checked; a re-parented worker idles at most this long


def exit_with_parent(poll_s: float = POLL_S) -> threading.Thread:
    """Start the watch in this process (a worker's initializer); returns its daemon thread."""
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(poll_s)
        os._exit(1)  # no cleanup: what the worker holds is the dead parent's business

    thread = threading.Thread(target=watch, name="exit-with-parent", daemon=True)
    thread.start()
    return thread
