"""The map-made costmap's shortest paths in a process of their own (``policy.costmap_process``).

scipy's Dijkstra (and the distance transform before it) hold the GIL for their whole run, 3-5 ms a plan: on the
planner's second thread they stall stage 1 on the first (its correlation's FFTs took 8 ms instead of 1.5). Run by
a child process they take the machine's other core instead, and the planner's threads wait only on a pipe.

* The child is ``python -m vbm.policy.path_worker``, started once per process (:func:`shared_worker`) on the first
  plan that asks; it reads requests on its stdin, answers on its stdout, and ends when its stdin closes (its
  parent gone, killed or not; Ctrl-C is the parent's, the child ignores it). A forked process starts a child of its
  own (the parent's pipe is left alone). It runs :func:`vbm.policy.navigation.path_costs`: the same function the
  thread runs, the same numbers.
* A request: a header (:data:`_HEADER`: H, W, the cell's row and column to start from, the pixel and the robot's
  inscribed radius in m) and the (H, W) occupancy, one byte a cell. The answer: (H, W) float64 path lengths in m.
* Until the child says it is ready (its imports take a few hundred ms), and for good once it fails (dies, answers
  wrongly or not within :data:`TIMEOUT_S`, is not up within :data:`READY_S`; one warning), the caller runs the
  function itself; so does a request whose answer a later request (another plan's) took over. A plan never waits on
  the child longer than :data:`TIMEOUT_S`, and never goes without its costmap.
"""

from __future__ import annotations

import logging
import os
import select
import struct
import subprocess
import sys
import threading
import time

import numpy as np

log = logging.getLogger(__name__)

_HEADER = struct.Struct("<4sIIIIdd")  # magic, H, W, v, u, pixel (m), radius (m)
_MAGIC = b"VBMP"
_READY = b"VBMR"
TIMEOUT_S = 2.0  # the longest a plan waits on the child's answer before it runs the search itself
READY_S = 60.0  # a child not up this long after its start is given up


def _read_exact(fd: int, n: int, timeout: float | None) -> bytes:
    """``n`` bytes from file descriptor ``fd``; EOFError at its end, TimeoutError when ``timeout`` s pass with
    nothing to read (None: wait)."""
    chunks, left = [], n
    while left:
        if timeout is not None and not select.select([fd], [], [], timeout)[0]:
            raise TimeoutError(f"no answer within {timeout} s")
        chunk = os.read(fd, left)
        if not chunk:
            raise EOFError("the path worker closed its pipe")
        chunks.append(chunk)
        left -= len(chunk)
    return b"".join(chunks)


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


def serve(fd_in: int = 0, fd_out: int = 1) -> None:
    """The child's loop: answer requests on ``fd_in`` on ``fd_out`` until ``fd_in`` ends."""
    from vbm.policy.navigation import path_costs

    _write_all(fd_out, _READY)
    while True:
        try:
            head = _read_exact(fd_in, _HEADER.size, None)
        except EOFError:
            return
        magic, H, W, v, u, pixel, radius = _HEADER.unpack(head)
        if magic != _MAGIC:
            return
        occ = np.frombuffer(_read_exact(fd_in, H * W, None), dtype=np.uint8).reshape(H, W).astype(bool)
        dist = path_costs(occ, pixel, radius, (v, u))
        _write_all(fd_out, np.ascontiguousarray(dist, dtype=np.float64).tobytes())


class PathWorker:
    """A child process running :func:`vbm.policy.navigation.path_costs` (module doc). :meth:`submit` hands it a
    request and returns at once; the answer's ``result()`` waits for it, or runs the search in the calling thread
    when the child cannot answer."""

    def __init__(self) -> None:
        self._lock = threading.Lock()  # one request on the pipe at a time
        self._ready = False
        self._failed: str | None = None
        self._waiting: object | None = None  # the request whose answer is on its way
        self._started = time.monotonic()
        self.pid = os.getpid()  # the process that started the child: a forked copy of this object leaves it alone
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "vbm.policy.path_worker"],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.DEVNULL,
                close_fds=True,
            )
        except OSError as exc:
            self._proc, self._failed = None, f"did not start ({exc})"

    @property
    def alive(self) -> bool:
        """Whether requests still go to the child (it started and has not failed)."""
        return self._proc is not None and self._failed is None and self.pid == os.getpid()

    def submit(self, occ: np.ndarray, pixel: float, radius: float, start_vu: tuple[int, int]) -> PathAnswer:
        """:func:`vbm.policy.navigation.path_costs` of these arguments: sent to the child when it is up (an answer
        not yet read is read and dropped first: its ``result()`` runs the search itself), else run here now."""
        args = (np.array(occ, dtype=bool), float(pixel), float(radius), tuple(int(i) for i in start_vu))
        H, W = args[0].shape
        v, u = args[3]
        if self.alive and 0 <= v < H and 0 <= u < W:  # the header's fields are unsigned: off the grid, here
            with self._lock:
                try:
                    if self._is_ready():
                        self._drop_waiting()
                        head = _HEADER.pack(_MAGIC, H, W, v, u, args[1], args[2])
                        _write_all(self._proc.stdin.fileno(), head + args[0].astype(np.uint8).tobytes())
                        answer = PathAnswer(self, args)
                        self._waiting = answer
                        return answer
                except (OSError, EOFError, TimeoutError, ValueError) as exc:
                    self._fail(f"{type(exc).__name__}: {exc}")
        return PathAnswer(None, args)

    def _collect(self, answer: PathAnswer) -> np.ndarray | None:
        """The child's answer to ``answer``'s request, or None (taken over by a later request, or the child
        failed)."""
        with self._lock:
            if self._waiting is not answer or not self.alive:
                return None
            self._waiting = None
            try:
                return self._read(answer.args[0].shape)
            except (OSError, EOFError, TimeoutError, ValueError) as exc:
                self._fail(f"{type(exc).__name__}: {exc}")
                return None

    def _read(self, shape: tuple[int, int]) -> np.ndarray:
        raw = _read_exact(self._proc.stdout.fileno(), shape[0] * shape[1] * 8, TIMEOUT_S)
        return np.frombuffer(raw, dtype=np.float64).reshape(shape).copy()

    def _drop_waiting(self) -> None:
        if self._waiting is not None:
            shape, self._waiting = self._waiting.args[0].shape, None
            self._read(shape)

    def wait_ready(self, timeout: float = 30.0) -> bool:
        """Wait up to ``timeout`` s for the child to be up; whether requests go to it now."""
        if self.alive and not self._ready:
            with self._lock:
                try:
                    self._is_ready(timeout)
                except (OSError, EOFError, TimeoutError, ValueError) as exc:
                    self._fail(f"{type(exc).__name__}: {exc}")
        return self.alive and self._ready

    def _is_ready(self, timeout: float = 0.0) -> bool:
        if not self._ready:
            fd = self._proc.stdout.fileno()
            if not select.select([fd], [], [], timeout)[0]:
                if time.monotonic() - self._started > READY_S:
                    raise TimeoutError(f"not up within {READY_S} s")
                return False  # still importing: this plan runs the search itself
            if _read_exact(fd, len(_READY), TIMEOUT_S) != _READY:
                raise ValueError("the path worker did not say it was ready")
            self._ready = True
        return True

    def _fail(self, why: str) -> None:
        self._failed = why
        log.warning("the costmap's path worker failed (%s); the planner's thread runs the search from now on", why)
        self.close()

    def close(self) -> None:
        """End the child (its stdin closed; killed if it does not end within a second)."""
        proc, self._proc = self._proc, None
        if proc is None or self.pid != os.getpid():  # a fork's copy: the child is its parent's
            return
        try:
            proc.stdin.close()
            proc.wait(timeout=1.0)
        except (OSError, subprocess.TimeoutExpired):
            proc.kill()
            proc.wait()
        finally:
            proc.stdout.close()


class PathAnswer:
    """A :meth:`PathWorker.submit` request's answer."""

    def __init__(self, worker: PathWorker | None, args: tuple) -> None:
        self.worker, self.args = worker, args
        self._value = None if worker is not None else _path_costs(*args)

    def result(self) -> np.ndarray:
        """(H, W) float64 path lengths in m: the child's, or made here (the same numbers)."""
        if self._value is None:
            got = self.worker._collect(self)
            self._value = got if got is not None else _path_costs(*self.args)
        return self._value


def request(
    occ: np.ndarray, pixel: float, radius: float, start_vu: tuple[int, int], worker: PathWorker | None = None
) -> PathAnswer:
    """The answer of :func:`vbm.policy.navigation.path_costs` to these arguments: asked of ``worker``'s child
    (:meth:`PathWorker.submit`), or (None) made here now."""
    if worker is not None:
        return worker.submit(occ, pixel, radius, start_vu)
    return PathAnswer(None, (occ, float(pixel), float(radius), tuple(int(i) for i in start_vu)))


def _path_costs(*args) -> np.ndarray:
    from vbm.policy.navigation import path_costs

    return path_costs(*args)


_SHARED: PathWorker | None = None
_SHARED_LOCK = threading.Lock()


def shared_worker() -> PathWorker:
    """This process's one :class:`PathWorker` (started on the first call, and again in a forked process; ended
    with the interpreter)."""
    global _SHARED
    with _SHARED_LOCK:
        if _SHARED is None or _SHARED.pid != os.getpid():
            import atexit

            _SHARED = PathWorker()
            atexit.register(_SHARED.close)
        return _SHARED


if __name__ == "__main__":
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: the child ends with its stdin
    serve()
