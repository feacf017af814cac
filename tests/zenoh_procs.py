"""Processes of the service for tests: the launcher of :mod:`sim_fleet` (free ports, `vgm` commands,
waiting until workers serve) with the tests' defaults, and watching a command that is interrupted."""

import os
import signal
import subprocess
import threading
import time
from contextlib import contextmanager
from pathlib import Path

from sim_fleet import free_port  # noqa: F401 (the tests import it from here)
from sim_fleet import free_endpoint, start_process, stop_processes, vgm_command, wait_until_serving

REPO = Path(__file__).resolve().parents[1]
VGM = vgm_command()


def spawn(args):
    """``vgm args`` started from the repository, its output discarded; in the tests' own process
    group, so that an interrupted test run takes it down too."""
    return start_process(vgm_command(*args), output=subprocess.DEVNULL, new_group=False, cwd=REPO)


stop = stop_processes  # SIGTERM every process still running, then wait for each (kill -9 after 30 s)


def wait_for_workers(endpoint, fleet, count, timeout=90.0, *, schedulers=1, zenoh_config=None):
    """Waits until each of ``schedulers`` schedulers' stats list ``count`` workers with their maps."""
    wait_until_serving(endpoint, fleet, workers=count, schedulers=schedulers, timeout_s=timeout,
                       zenoh_config=zenoh_config)


@contextmanager
def one_worker_service(map_path, fleet):
    """A scheduler and one worker (``w0``) on a free loopback port: yields ``(endpoint, fleet)``."""
    endpoint = free_endpoint()
    procs = [spawn(["scheduler", "--listen", endpoint, "--fleet", fleet]),
             spawn(["worker", "--id", "w0", "--map", str(map_path), "--connect", endpoint, "--fleet", fleet])]
    try:
        wait_for_workers(endpoint, fleet, 1)
        yield endpoint, fleet
    finally:
        stop(procs)


class Output:
    """``proc``'s stdout (stderr too, if sent there) read by a thread as it comes, so that a test can
    act once the command has printed something."""

    def __init__(self, proc: subprocess.Popen):
        self.chunks: list[bytes] = []
        self.changed = threading.Condition()
        self.thread = threading.Thread(target=self._read, args=(proc.stdout,), daemon=True)
        self.thread.start()

    def _read(self, stream) -> None:
        for chunk in iter(lambda: stream.read1(4096), b""):
            with self.changed:
                self.chunks.append(chunk)
                self.changed.notify_all()
        with self.changed:
            self.chunks.append(b"")  # the end
            self.changed.notify_all()

    @property
    def text(self) -> str:
        with self.changed:
            return b"".join(self.chunks).decode(errors="replace")

    def wait_for(self, text: str, timeout: float) -> bool:
        """True once ``text`` has been printed; False at the end of the output or after ``timeout`` seconds."""
        with self.changed:
            return self.changed.wait_for(lambda: text in self.text or (self.chunks and self.chunks[-1] == b""),
                                         timeout) and text in self.text


def descendants(pid: int) -> list[int]:
    """The pids of ``pid``'s children, theirs and so on (read from /proc: Linux)."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            parent = int(stat.read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(parent, []).append(int(stat.parent.name))
    found, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            found.append(child)
            todo.append(child)
    return found


def running(pid: int) -> bool:
    """True while ``pid`` is a live process (a zombie is not)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def left_running(pids, grace_s: float = 5.0) -> list[int]:
    """Those of ``pids`` still running after up to ``grace_s`` seconds (a helper such as
    multiprocessing's resource tracker ends by itself once its parent is gone); they are killed."""
    deadline = time.monotonic() + grace_s
    while any(running(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    alive = [p for p in pids if running(p)]
    for pid in alive:
        os.kill(pid, signal.SIGKILL)
    return alive


def interrupted(args, *, ready: str, children_at_least: int, interrupt, within_s: float,
                new_session: bool = False) -> tuple[int, float, str, list[int]]:
    """Runs ``vgm args``; once it has printed ``ready``, 3 s later, calls ``interrupt(proc)`` (a
    signal to it or to its group) and waits up to ``within_s`` for it to end. Returns the exit code,
    the seconds it took to end, its output, and those of its descendants when interrupted (at least
    ``children_at_least`` of them) still running after it (then killed)."""
    proc = subprocess.Popen(VGM + list(args), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=new_session)
    output = Output(proc)
    children: list[int] = []
    try:
        assert output.wait_for(ready, timeout=180), output.text
        time.sleep(3.0)
        children = descendants(proc.pid)
        assert len(children) >= children_at_least, children
        stopped = time.monotonic()
        interrupt(proc)
        code = proc.wait(timeout=within_s)
        took = time.monotonic() - stopped
    finally:
        if proc.poll() is None:
            proc.kill()
        leftovers = left_running(children)
    output.thread.join(timeout=10)
    return code, took, output.text, leftovers
