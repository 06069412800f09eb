"""Loopback harness of the test bench (the tests, the fault suite, the benchmarks): two zenoh sessions on a free
loopback port, always closed, and a polling wait."""

from __future__ import annotations

import contextlib
import time

from vbm.common.config import ZenohSettings
from vbm.execution.zconfig import loopback_settings, open_session


@contextlib.contextmanager
def session_pair(settings: ZenohSettings | None = None, connect_timeout: float = 5.0):
    """Yield ``(settings, planner_session, robot_session)`` connected over tcp on 127.0.0.1.

    The planner session listens on a free port, the robot session connects to it; multicast scouting is off.
    Both are closed on exit, whatever happens.
    """
    settings = settings or loopback_settings()
    planner = open_session(settings, "planner")
    robot = None
    try:
        robot = open_session(settings, "robot")
        deadline = time.perf_counter() + connect_timeout
        while not robot.info.peers_zid():
            if time.perf_counter() > deadline:
                raise TimeoutError(f"robot session did not connect to {settings.endpoint} in {connect_timeout} s")
            time.sleep(0.01)
        yield settings, planner, robot
    finally:
        if robot is not None:
            robot.close()
        planner.close()


def wait_until(pred, timeout: float = 2.0, period: float = 0.005) -> bool:
    """Poll ``pred()`` until it is true or ``timeout`` s pass; returns its last value."""
    deadline = time.perf_counter() + timeout
    while True:
        v = pred()
        if v or time.perf_counter() > deadline:
            return bool(v)
        time.sleep(period)
