"""End a benchmark's child processes if the benchmark itself is killed (SIGKILL leaves no ``finally``).

    from orphan_guard import start_guard
    guard = start_guard([p.pid for p in children])   # after the children started
    ...
    guard.stop()                                       # the benchmark ended them itself

``start_guard`` starts a small watcher process (``python -c``, no other imports) that polls its parent every
0.5 s; once the parent is gone it sends SIGTERM to each listed process that is still the one it was (same
start time in /proc), waits up to 15 s for them to finish (a daemon lands first) and SIGKILLs what is left.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

_CODE = r"""
import os, signal, sys, time
parent = int(sys.argv[1])
def start(pid):
    try:
        return open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[19]
    except OSError:
        return None
pids = {int(p): start(int(p)) for p in sys.argv[2:]}
signal.signal(signal.SIGTERM, lambda *a: sys.exit(0))
while os.getppid() == parent:
    time.sleep(0.5)
left = [p for p, s in pids.items() if s is not None and start(p) == s]
for p in left:
    try:
        os.kill(p, signal.SIGCONT); os.kill(p, signal.SIGTERM)
    except OSError:
        pass
end = time.time() + 15
while time.time() < end and any(start(p) == pids[p] for p in left):
    time.sleep(0.2)
for p in left:
    if start(p) == pids[p]:
        try:
            os.kill(p, signal.SIGKILL)
        except OSError:
            pass
"""


class Guard:
    def __init__(self, proc: subprocess.Popen):
        self.proc = proc

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def start_guard(pids, python: str = sys.executable) -> Guard:
    """Watch this process; end ``pids`` should it die without ending them."""
    import os

    return Guard(subprocess.Popen([python, "-c", _CODE, str(os.getpid()), *map(str, pids)],
                                  stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                  cwd=str(Path(__file__).resolve().parent)))
