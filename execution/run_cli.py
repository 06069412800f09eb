"""``vbm-run``: the live map-and-plan loop over zenoh.

``--robot external`` (a real robot, or ``vbm-robot --sim``, at the configured endpoint): one decision after
another, each on the robot's latest pose from ``<ns>/<robot>/pose``; no simulator is needed. ``--world sim``
makes every decision an episode of the simulator (a new room per seed, the robot reset into it);
``--robot embedded`` runs the world's robot in this process (the planner's zenoh session listens on a
free loopback port and the robot connects to it), which is the README's demo.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import typer

from vbm.common.cli import ConfigOpt, DumpOpt, check_writable, effective_config
from vbm.execution.loop import SHOWN_STAGES

app = typer.Typer(add_completion=False)
PLOT_FRAMES = 6  # decisions drawn by --plot (the first ones)
EpisodesOpt = Annotated[
    int | None,
    typer.Option(
        min=1, help="decisions to make (with a world: episodes, one room each); default 5, --forever: no limit"
    ),
]
MapOpt = Annotated[
    str | None,
    typer.Option("--map", help="map source (run.map_source): sim-ortho (default) | sim-rig | cameras | file:ORTHO.npz"),
]
TargetOpt = Annotated[
    str | None,
    typer.Option(
        help="the object to grasp: x,y,z[,size] (m, world frame; z: its centre, size: its edge, 0.075) until "
        "one arrives on <ns>/planner/target (default: that key, else the green cube found by colour)"
    ),
]
RobotDescriptionOpt = Annotated[
    str | None,
    typer.Option(
        "--robot-description",
        help="robot.description: a shipped robot (husky_panda, box_iiwa) or a YAML path; the planner, the models "
        "it loads and the simulated robot are that robot's",
    ),
]
ForeverOpt = Annotated[
    bool,
    typer.Option(
        help="decide until SIGINT or SIGTERM (no count limit unless --episodes is given), then end cleanly; "
        "a robot that went away is waited for without end (run.robot_wait_s: .inf)"
    ),
]


def _ms(v) -> str:
    return "-" if v is None else f"{1000 * v:.1f}"


def _line(r) -> str:
    """One line per decision (a :class:`vbm.execution.records.DecisionRecord`)."""
    stages = "  ".join(f"{s} {_ms(r.latency_s.get(s))}" for s in SHOWN_STAGES)
    extra = f" path {r.path_length_m:.2f} m" if isinstance(r.path_length_m, (int, float)) else ""
    why = f" ({r.reason[:70]})" if r.reason else ""
    seed = "-" if r.seed is None else r.seed
    return f"episode {r.episode:>3} seed {seed:>4}: {r.outcome:<14} goals {len(r.attempts)}{extra}{why} | ms: {stages}"


def _table(summary: dict) -> str:
    rows = [f"planner: {summary['planner']}   map: {summary['map_source']}"]
    sr = summary["success_rate"]
    n_cand = summary["n_episodes"] - summary["episodes_no_candidate"]
    rows.append(
        f"success {'-' if sr is None else f'{100 * sr:.1f} %'} over {n_cand}"
        f" episodes with a candidate ({summary['episodes_no_candidate']} without); goals sent "
        f"{summary['goals_sent']}, acked {summary['goals_acked']}; outcomes {summary['outcomes']}"
    )
    rows.append("latency (ms)   median      p90      max")
    for stage, d in summary["latency_s"].items():
        rows.append(f"  {stage:<10} {1000 * d['median']:>8.2f} {1000 * d['p90']:>8.2f} {1000 * d['max']:>8.2f}")
    return "\n".join(rows)


def save_plot(path: Path, frames: list, title: str) -> None:
    """Fig. 1-like panels: ortho image, candidates (yellow), choice (green), failed tries (red), start (white)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from vbm.mapping.plots import draw_scene

    frames = frames[:PLOT_FRAMES]
    n = len(frames)
    cols = min(n, 3)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 4.8 * rows), dpi=100, squeeze=False)
    for ax in axes.flat[n:]:
        ax.axis("off")
    for ax, (rec, om, plan) in zip(axes.flat, frames, strict=False):
        draw_scene(ax, om, plan.mask, {"robot": rec.start or None})
        for att in rec.attempts:
            if not att.sent:
                continue
            x, y, yaw = att.pose
            ok = att.final == "succeeded"
            colour = "lime" if ok else "red"
            ax.annotate(
                "",
                xy=(x + 0.45 * np.cos(yaw), y + 0.45 * np.sin(yaw)),
                xytext=(x, y),
                arrowprops={"arrowstyle": "-|>", "color": colour, "lw": 2.5},
            )
            ax.plot([x], [y], "o", color=colour, ms=5)
        seed = "" if rec.seed is None else f" (seed {rec.seed})"
        ax.set_title(f"ep {rec.episode}{seed}: {rec.outcome}", fontsize=9)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


@app.command()
def run(
    config: ConfigOpt = None,
    dump_config: DumpOpt = False,
    episodes: EpisodesOpt = None,
    seed: Annotated[int, typer.Option(help="world: room seed of the first episode (then +1 each)")] = 0,
    record: Annotated[Path | None, typer.Option(help="write an MCAP recording here")] = None,
    json_out: Annotated[Path | None, typer.Option("--json", help="write the summary JSON here")] = None,
    plot: Annotated[Path | None, typer.Option(help="PNG: ortho map, candidates and choice per decision")] = None,
    robot: Annotated[
        str, typer.Option(help="external (a robot on the network) | embedded (the world's robot here)")
    ] = "embedded",
    world: Annotated[
        str | None,
        typer.Option(
            help="world driver that sets up the room before each decision: sim | none (default: sim "
            "with --robot embedded, none with --robot external)"
        ),
    ] = None,
    endpoint: Annotated[
        str | None, typer.Option(help="zenoh endpoint to listen on (default: free loopback port)")
    ] = None,
    planner: Annotated[str | None, typer.Option(help="planner name (run.planner; default vbm)")] = None,
    map_source: MapOpt = None,
    calib: Annotated[Path | None, typer.Option(help="calib file of the cameras (cameras.calib; --map cameras)")] = None,
    trigger: Annotated[
        bool, typer.Option(help="make each decision when a message arrives on <ns>/planner/trigger (any payload)")
    ] = False,
    forever: ForeverOpt = False,
    quiet: Annotated[bool, typer.Option(help="only the summary")] = False,
    target: TargetOpt = None,
    robot_description: RobotDescriptionOpt = None,
) -> None:
    """Map, plan, send the goal over zenoh, wait for the robot, log; per-stage latency and outcome per decision.

    Examples:

      vbm-run --episodes 5 --seed 0 --record out/demo.mcap --json out/demo.json --plot out/demo.png

      vbm-run --robot external --endpoint tcp/192.168.1.10:7447 --map MY_SOURCE --planner vbm --episodes 1

      vbm-run --robot external --map MY_SOURCE --planner vbm --trigger --episodes 100   # on request

      vbm-run --robot external --map cameras --calib calib.yaml --planner vbm --episodes 1

      vbm-run --config my_rig.yaml --dump-config        # the effective config tree, as YAML

      vbm-run --robot-description robots/box_iiwa.yaml --episodes 3   # another robot, with its own models
    """
    from vbm.common.config import ConfigError
    from vbm.execution.loop import LoopError
    from vbm.execution.zconfig import SessionError

    world_name = _world_name(robot, world)
    episodes = episodes if episodes is not None or forever else 5  # None: no count limit (--forever)
    overrides = {"run.planner": planner, "run.map_source": map_source, "cameras.calib": calib}
    overrides |= {"zenoh.endpoint": endpoint, "run.robot_wait_s": float("inf") if forever else None}
    overrides["robot.description"] = robot_description
    t_start = time.perf_counter()
    opened: list = []
    stages = None
    records: list = []  # DecisionRecord
    stopped = error = None
    writable, stop = False, _Stop().install()  # SIGINT / SIGTERM: the run ends after the current decision
    try:
        for path, what in ((record, "--record"), (json_out, "--json"), (plot, "--plot")):
            check_writable(path, what)
        writable = True
        cfg = effective_config(config, overrides, dump_config)
        cfg = _endpoint_for(cfg, robot)
        stages = _open_stages(cfg, world_name, robot, record, episodes, seed, opened, target)
        stopped = _decide(stages, episodes, seed, trigger, quiet, records, stop)
    except (ConfigError, SessionError, LoopError, ValueError) as exc:
        error = str(exc).splitlines()[0]
    finally:
        _close(opened)
    with stop:  # the summary is written with the handlers still in place (restored on the way out)
        if error is not None:
            _fail(error, json_out if writable else None, stages, records, seed, robot, world_name)
        _report(stages, records, stopped, seed, robot, world_name, t_start, json_out, record, plot)


def _world_name(robot: str, world: str | None) -> str:
    if robot not in ("embedded", "external"):
        typer.echo(f"error: --robot must be embedded or external, got {robot!r}", err=True)
        raise typer.Exit(2)
    name = world if world is not None else ("sim" if robot == "embedded" else "none")
    if name == "none" and robot == "embedded":
        typer.echo("error: --robot embedded needs a world that provides the robot (--world sim)", err=True)
        raise typer.Exit(2)
    return name


def _endpoint_for(cfg, robot: str):
    """The embedded demo listens on a free loopback port unless an endpoint was given (file or flag)."""
    from vbm.execution.zconfig import free_port

    if robot == "embedded" and "endpoint" not in cfg.zenoh.model_fields_set:
        return cfg.model_copy(update={"zenoh": cfg.zenoh.with_endpoint(f"tcp/127.0.0.1:{free_port()}")})
    return cfg


@dataclass
class _Stages:
    """What a run opened: its config, world, planner, map source, link, recorder and loop."""

    cfg: object
    world_name: str
    world: object
    planner: object
    source: object
    link: object
    loop: object
    ended_by: str | None = None  # the signal that ended the run (SIGINT, SIGTERM), if one did


def _open_stages(
    cfg, world_name: str, robot: str, record: Path | None, episodes: int, seed: int, opened: list, target=None
):
    """World, planner and map source from the registry, the zenoh sessions and link, the recorder, the loop;
    everything opened is appended to ``opened`` (closed in reverse order by the caller)."""
    from vbm.common import registry
    from vbm.execution.loop import LiveLoop
    from vbm.execution.target import parse_target
    from vbm.execution.transport import PlannerLink
    from vbm.execution.zconfig import open_session
    from vbm.mapping.saved import source_name

    fixed = None if target is None else parse_target(target)  # --target (ValueError: one line)
    zs, rs, ws = cfg.zenoh, cfg.run, cfg.workspace
    the_world = None
    if world_name != "none":
        the_world = registry.make("world", world_name)
        the_world.configure(cfg)
    source = registry.make("map_source", source_name(rs.map_source), ws, cfg)  # file:PATH -> the source `file`
    opened.append(source)
    if the_world is not None and getattr(source, "fixed_room", False):
        raise ValueError(
            f"--map {rs.map_source} is one fixed room, but --world {world_name} sets up a new room for every "
            "decision: run it with --robot external --world none (a robot in the mapped room)"
        )
    the_planner = registry.make("planner", rs.planner, ws, cfg)
    if the_planner.needs_true_state and the_world is None:
        raise ValueError(f"planner {rs.planner!r} reads the true state of a simulated room: add --world sim")
    ps = open_session(zs, "planner")
    opened.append(ps)
    if robot == "embedded":
        rsess = open_session(zs, "robot")
        opened.append(rsess)
        opened.append(the_world.embedded_robot(rsess, cfg))
    link = PlannerLink(ps, zs.keys, publish_ros_goal=zs.publish_ros_goal)
    opened.append(link)
    if hasattr(source, "attach"):
        source.attach(ps, zs.keys)
    recorder = None
    if record is not None:
        recorder = _recorder(cfg, record, world_name, episodes, seed, robot, the_planner, source.label)
        opened.append(recorder)
    live_tf = _live_tf(cfg, ps, link)
    if live_tf is not None:
        opened.append(live_tf)
    loop = LiveLoop(link, source, the_planner, rs, recorder, workspace=ws, target=fixed, live_tf=live_tf)
    if fixed is not None:
        typer.echo(f"target: {fixed.x}, {fixed.y}, {fixed.z} (size {fixed.size} m), until one on {zs.keys.target}")
    typer.echo(
        f"planner: {the_planner.label}; map: {source.label}; world: {world_name}; zenoh {zs.endpoint}, "
        f"robot '{zs.robot}'"
    )
    return _Stages(cfg, world_name, the_world, the_planner, source, link, loop)


def _live_tf(cfg, session, link):
    """The rig, the robot and the goal on tf / tf_static (``zenoh.publish_tf``), or None."""
    from vbm.common.keys import ActionKeys
    from vbm.execution.tf_live import LiveTF

    zs, rb = cfg.zenoh, cfg.robot
    if not zs.publish_tf:
        return None
    keys = ActionKeys(rb.nav2.action, rb.nav2.ros_namespace)
    pose = lambda: link.board.pose  # noqa: E731 - the latest pose the robot published
    return LiveTF(
        session, keys, zs.world_frame, rb.map_frame, rb.map_from_world, pose, zs.tf_period_s, zs.tf_cameras
    ).start()


def _auto_stage1(planner) -> str | None:
    """The name of the shipped stage-1 model ``policy.stage1_model: auto`` fell back to (the robot has none of its
    own), or None: a recording names it, so that it replays with the same model after the default moves on."""
    from vbm.policy.plan import DEFAULT_STAGE1_MODEL, stage1_model_path

    path = getattr(getattr(getattr(planner, "policy", None), "stage1", None), "path", None)
    if path is None:
        return None
    return DEFAULT_STAGE1_MODEL if Path(path).resolve() == stage1_model_path(DEFAULT_STAGE1_MODEL).resolve() else None


def _recorder(cfg, path: Path, world_name: str, episodes: int, seed: int, robot: str, planner, source: str):
    """The MCAP recorder; the recording keeps the whole tree (``tree``) and the run's own facts. The tree's
    ``policy.runtime`` is the one that ran (``auto`` resolved, where both networks ran on one), so that a replay
    on another machine runs the networks as the run did, and its ``policy.stage1_model`` names the shipped model
    ``auto`` fell back to (:func:`_auto_stage1`)."""
    from vbm.common.config import config_dict
    from vbm.logs.recorder import McapRecorder

    zs, rs = cfg.zenoh, cfg.run
    tree = config_dict(cfg)
    ran = set((getattr(getattr(planner, "policy", None), "runtimes", None) or {}).values()) - {"none"}
    if len(ran) == 1 and tree.get("policy", {}).get("runtime") == "auto":
        tree["policy"]["runtime"] = ran.pop()
    named = _auto_stage1(planner)
    if named is not None and tree.get("policy", {}).get("stage1_model") == "auto":
        tree["policy"]["stage1_model"] = named
    meta = {
        "zenoh": zs.model_dump(mode="json"),
        "run": rs.model_dump(mode="json"),
        "workspace": cfg.workspace.model_dump(),
        "scene": dict(cfg.scene),
        "world": world_name,
        "episodes": episodes,
        "seed": seed,
        "robot": robot,
        "planner_label": planner.label,
        "map_source": source,
        "tree": tree,
    }
    return McapRecorder(
        path,
        world_frame=zs.world_frame,
        config=meta,
        chunk_size=cfg.record.chunk_size,
        map_frame=cfg.robot.map_frame,
        map_from_world=cfg.robot.map_from_world,
    )


def _decide(
    st: _Stages, episodes: int | None, seed: int, trigger: bool, quiet: bool, records: list, stop: _Stop
) -> str | None:
    """The decisions, one after another (on a trigger message each, with ``trigger``), ``episodes`` of them
    (None: until a signal); -> why the run stopped early (None: it made them all, or a signal ended a run without
    a count limit). Records are appended to ``records`` as they are made. A robot that goes
    away ends its decision (``robot_offline``), not the run: the run waits ``run.robot_wait_s`` for it to come
    back and goes on (a decision it could not start is made again); a room the world could not set up is a
    ``reset_failed`` decision. ``stop`` (SIGINT / SIGTERM) ends the run between decisions."""
    from vbm.execution.loop import LoopError, RobotOffline, WorldError

    loop, link = st.loop, st.link
    of = "" if episodes is None else f" of {episodes}"
    loop.wait_robot()
    stop.guard(link)
    requests = threading.Semaphore(0)
    if trigger:
        link.on_trigger(lambda _payload: requests.release())
        typer.echo(f"waiting for a message on {st.cfg.zenoh.keys.trigger} before each decision")
    i = 0
    try:
        while (episodes is None or i < episodes) and not stop.is_set():
            try:
                if trigger and not _wait_trigger(requests, link, stop):
                    break  # stopped while waiting for a request
                r = _one_decision(st, i, seed)
            except RobotOffline as exc:
                if _robot_back(st, exc, stop):
                    continue  # the same decision again
                if stop.is_set():
                    break
                return f"stopped after {len(records)}{of} decisions: {_first(exc)}"
            except WorldError as exc:
                r = loop.failed(i, seed + i if st.world is not None else None, "reset_failed", str(exc))
            records.append(r)
            del loop.frames[PLOT_FRAMES:]  # a run without end keeps the pictures of its first decisions only
            i += 1
            if not quiet:
                typer.echo(_line(r))
            more = episodes is None or i < episodes
            if r.outcome == "robot_offline" and more and not _robot_back(st, RobotOffline(r.reason), stop):
                if stop.is_set():
                    break
                return f"stopped after {len(records)}{of} decisions: the robot did not come back"
    except LoopError as exc:
        return f"stopped after {len(records)}{of} decisions: {_first(exc)}"
    except KeyboardInterrupt:
        return f"interrupted after {len(records)}{of} decisions"
    st.ended_by = stop.signal
    if stop.is_set():
        typer.echo(f"{stop.signal}: ended after {len(records)} decisions")
        if episodes is not None and i < episodes:
            return f"interrupted ({stop.signal}) after {len(records)}{of} decisions"
    return None


def _first(exc: Exception) -> str:
    return str(exc).splitlines()[0]


def _wait_trigger(requests: threading.Semaphore, link, stop: _Stop) -> bool:
    """Wait for a trigger message; -> False when a signal came first.

    Raises:
        RobotOffline: the robot went away while waiting.
    """
    from vbm.execution.loop import RobotOffline

    while not requests.acquire(timeout=0.2):
        if stop.is_set():
            return False
        if link.board.alive is False:
            raise RobotOffline("the robot went offline")
    return True


def _one_decision(st: _Stages, i: int, seed: int):
    """Decision ``i``: the world sets up its room first (if there is a world)."""
    if st.world is None:
        return st.loop.decide(i)
    setup = st.world.prepare(st.loop, i, seed + i)
    return st.loop.decide(i, setup.robot_pose, setup.scene, setup.seed, setup.prep_s)


def _robot_back(st: _Stages, why: Exception, stop: _Stop) -> bool:
    """Wait ``run.robot_wait_s`` for the robot to come back (saying so), or until a signal; -> whether it did."""
    wait = st.cfg.run.robot_wait_s
    if wait <= 0:
        return False
    how = "without end" if wait == float("inf") else f"up to {wait:.0f} s"
    typer.echo(f"warning: {str(why).splitlines()[0]}; waiting {how} for it to come back", err=True)
    deadline = time.perf_counter() + wait
    back = False
    while not (back or stop.is_set() or time.perf_counter() >= deadline):
        back = st.loop.wait_back(min(0.5, max(0.0, deadline - time.perf_counter())))
    gone = "stopped waiting for the robot" if stop.is_set() else "the robot did not come back"
    typer.echo("the robot is back" if back else gone, err=True)
    return back


class _Stop:
    """SIGINT and SIGTERM while ``vbm-run`` runs (the same for both): the first ends the run after the current
    decision (the recording is closed, the summary written); a second abandons that decision: the goal in flight
    is cancelled (:meth:`vbm.execution.transport.PlannerLink.cancel`) and no further goal is sent (the decision
    ends ``interrupted``); a third raises KeyboardInterrupt. Installed from the main thread only (elsewhere
    signals keep their handlers), and the handlers it replaced are put back by :meth:`restore`."""

    SIGNALS = ("SIGINT", "SIGTERM")

    def __init__(self) -> None:
        self._event = threading.Event()
        self.signal: str | None = None  # the first signal's name
        self.count = 0
        self.abandon = False
        self._old: dict = {}
        self._link = None
        self._goal: str | None = None  # the id of the last goal sent

    def install(self) -> _Stop:
        import signal

        if threading.current_thread() is threading.main_thread():
            for name in self.SIGNALS:
                sig = getattr(signal, name)
                self._old[sig] = signal.signal(sig, self._on_signal)
        return self

    def restore(self) -> None:
        import signal

        for sig, old in self._old.items():
            signal.signal(sig, old if old is not None else signal.SIG_DFL)
        self._old = {}

    def is_set(self) -> bool:
        return self._event.is_set()

    def __enter__(self) -> _Stop:
        return self

    def __exit__(self, *exc) -> None:
        self.restore()

    def _on_signal(self, signum, _frame) -> None:
        import os
        import signal

        name = signal.Signals(signum).name
        self.count += 1
        if self.count == 1:
            self.signal = name
            self._event.set()
            msg = f"{name}: ending the run after the current decision (a second signal abandons it)"
        elif self.count == 2:
            self.abandon = True
            msg = f"{name}: abandoning the current decision (its goal is cancelled)"
            goal, link = self._goal, self._link
            if goal is not None and link is not None:  # not from the handler: zenoh may be busy on this thread
                threading.Thread(target=self._cancel, args=(link, goal), daemon=True).start()
        else:
            raise KeyboardInterrupt
        os.write(2, f"{msg}\n".encode())  # no buffered print in a signal handler

    @staticmethod
    def _cancel(link, goal_id: str) -> None:
        try:
            link.cancel(goal_id)
        except Exception:  # noqa: BLE001 - a closed session: the robot's planner watch stops it
            pass

    def guard(self, link) -> None:
        """Route ``link.send_goal`` and ``link.wait_result`` through here. After a second signal no goal is sent
        (an :class:`~vbm.execution.transport.AckResult` without status) and the wait for the goal in flight ends
        at once, without a final status unless it succeeded: the decision ends ``interrupted`` (the loop tells
        the robot to cancel it, :meth:`vbm.execution.loop.LiveLoop._give_up`)."""
        import dataclasses

        from vbm.execution.messages import SUCCEEDED
        from vbm.execution.transport import AckResult

        send, wait, why = link.send_goal, link.wait_result, "interrupted: a second signal abandoned the decision"

        def send_goal(goal, ack_timeout: float = 0.5, retries: int = 2):
            if self.abandon:
                return AckResult(None, 0, None, why)
            self._goal = goal.id
            return send(goal, ack_timeout, retries)

        def wait_result(goal_id: str, timeout: float):
            t0 = time.perf_counter()
            while True:  # in slices, so that a second signal ends the wait
                left = timeout - (time.perf_counter() - t0)
                res = wait(goal_id, max(0.0, min(0.2, left)))
                done = res.status is not None or not res.reason.startswith("result_timeout")
                if self.abandon and not (res.status is not None and res.status.state == SUCCEEDED):
                    return dataclasses.replace(res, status=None, reason=why, wait_s=time.perf_counter() - t0)
                if done or left <= 0.2:
                    reason = res.reason if done else f"result_timeout: no final status in {timeout:.1f} s"
                    return dataclasses.replace(res, reason=reason, wait_s=time.perf_counter() - t0)

        self._link = link
        link.send_goal, link.wait_result = send_goal, wait_result


def _close(opened: list) -> None:
    for obj in reversed(opened):
        try:
            (obj.stop if hasattr(obj, "stop") else obj.close)()
        except Exception:  # noqa: BLE001 - best effort shutdown
            pass


def _write_json(path: Path | None, summary: dict) -> None:
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(summary, indent=1, default=float))
        typer.echo(f"wrote {path}")


def _fail(error: str, json_out: Path | None, st, records, seed, robot, world_name) -> None:
    """A run that ended in an error: one line, the decisions it made in the JSON (the summary is always
    written), exit 2."""
    from vbm.execution.loop import summarise

    typer.echo(f"error: {error}", err=True)
    planner = None if st is None else st.planner.label
    source = None if st is None else st.source.label
    summary = summarise(records, planner, source)
    _write_json(json_out, {"error": error, **summary, "seed": seed, "robot": robot, "world": world_name})
    raise typer.Exit(2)


def _report(st, records, stopped, seed, robot, world_name, t_start, json_out, record, plot) -> None:
    """The summary table, JSON, recording and plot; exit 1 if the run stopped early."""
    from vbm.common.cli import machine
    from vbm.execution.loop import summarise

    summary = summarise(records, st.planner.label, st.source.label)
    summary.update(seed=seed, wall_s=time.perf_counter() - t_start, robot=robot, endpoint=st.cfg.zenoh.endpoint)
    summary["world"] = world_name
    summary["stopped"] = stopped
    summary["signal"] = st.ended_by  # SIGINT / SIGTERM: the signal that ended the run (None: none did)
    summary["machine"] = machine()
    typer.echo(_table(summary))
    _write_json(json_out, summary)
    if record is not None:
        typer.echo(f"wrote {record}")
    if plot is not None and st.loop.frames:
        sr = summary["success_rate"]
        save_plot(
            plot,
            st.loop.frames,
            f"vbm-run: planner {st.planner.label}, map {st.cfg.run.map_source}; candidates yellow, choice green, "
            f"failed red; success {'-' if sr is None else f'{100 * sr:.0f} %'}",
        )
        typer.echo(f"wrote {plot}")
    if stopped:
        typer.echo(f"error: {stopped}", err=True)
        raise typer.Exit(1)


def main() -> None:
    from vbm.common.cli import run_app

    run_app(app, "vbm-run")


if __name__ == "__main__":
    main()
