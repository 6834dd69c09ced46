"""Running a :class:`~h2df_bringup.rig.plan.GraphPlan`: the nodes as processes, started in the order of their roles
and stopped in reverse, watched through :class:`~h2df_bringup.rig.watch.GraphWatch`.

A stage starts once every node before it is up in the ROS graph; before the
stage whose source makes the first engine cycle, the runner waits until the
recorder's subscriptions matched every publisher of the graph, so that no
topic misses a cycle. The run ends when the source has run its cycles; the
nodes are then stopped with SIGINT in reverse order, the recorder last. A node
that exits early stops the run (:class:`NodeDied`), except an agent: the
selector goes on with the other candidates or the fallback, and the run goes on
too. For the fault matrix, :meth:`RigRun.kill` kills a node mid-run on purpose
(the run goes on without it) and :meth:`RigRun.restart` starts it again.
"""

from __future__ import annotations

import contextlib
import dataclasses
import pathlib
import signal
import subprocess
import time
from dataclasses import dataclass, field

import rclpy
from h2df_common.recorder_status import describe_unmatched
from h2df_common.topics import ENGINE_CYCLE_TOPIC, SELECTOR_STATUS_TOPIC
from rclpy.context import Context
from tqdm import tqdm

from h2df_bringup.processes import find_executable, ros_args, running, stop
from h2df_bringup.rig.plan import GraphPlan, NodeLaunch, Role
from h2df_bringup.rig.record import CONFIG_FILE  # noqa: F401  (re-exported for the readers of a run)
from h2df_bringup.rig.record import LOG_DIR, log_path, make_run_dir, node_entry, write_config
from h2df_bringup.rig.watch import GraphWatch

STARTED_BY = "h2df rig run"
"""``started_by`` of the runner's ``config.json``."""
DRAIN_TIMEOUT_S = 5.0
"""Longest wait, after the source's last cycle, for the last decision and for the recorder to have made it safe."""
BACKGROUND_ROLES = (Role.RECORDER,)
"""With ``--clock realtime``, roles whose nodes start at a lower CPU priority (``BACKGROUND_NICE``), a deployment
choice: on a busy computer the nodes of the loop get the cores first; the recorder has a whole cycle to write and
a queue of 1,000 messages (docs/graph.md, Latency)."""
BACKGROUND_NICE = 10
"""How much lower (``nice -n``) the background nodes run."""
CYCLE_CRITICAL_ROLES = (Role.AGENT, Role.SELECTOR, Role.REFERENCE, Role.SOURCE, Role.MABX)
"""With ``--clock realtime``, roles whose nodes run under the real-time scheduler (SCHED_FIFO) at
``CYCLE_CRITICAL_PRIORITY`` where the runner may set it (root or CAP_SYS_NICE; else at the usual priority, with a
warning), another deployment choice: no other process of the computer preempts them within a cycle. The agents
and the selector answer each cycle, from the reference's request (at nice 10 on a busy enough computer two cycles
of lead were too few: the agents, without a request, offered nothing and the fallback map drove); the plant node
or the bridge with the virtual MABX stand for the engine's own real-time controller, which runs each cycle on time
and drops a report older than the bridge's 0.04 s deadline (on a busy computer at the usual priority, a late tick
or a late report was a cycle on the fallback)."""
CYCLE_CRITICAL_PRIORITY = 10


class NodeDied(RuntimeError):
    """A node of the graph exited before the end of the run; the message names it and its log."""


def command_line(launch: NodeLaunch, params_file: pathlib.Path, namespace: str = "") -> list[str]:
    """The command line that starts ``launch``'s node (in ``namespace``), as ``ros2 run`` would."""
    return [str(find_executable(launch.package, launch.executable)),
            *ros_args(launch.parameters, params_file, launch.name, namespace)]


@dataclass
class NodeRecord:
    """What the run knows about one started node."""

    launch: NodeLaunch
    command: list[str]
    process: subprocess.Popen
    log: pathlib.Path
    parameters: dict[str, object] = field(default_factory=dict)
    """Its parameters as the node reported them once it was up."""
    died_at_cycle: int | None = None
    """The newest engine cycle when it exited early (-1: before the first; None: it did not)."""
    killed: bool = False
    """Whether its process was killed on purpose (:meth:`RigRun.kill`) and not restarted since."""
    kills: list[dict] = field(default_factory=list)
    """Each kill on purpose: the newest engine cycle then (``at_cycle``), when (``time_ns``, wall clock), the
    ``signal``, the process's ``exit_status`` and its ``log``."""


class RigRun:
    """One run of a :class:`GraphPlan`: ``with RigRun(plan) as run: run.wait()``.

    Entering starts the nodes stage by stage (:attr:`GraphPlan.stages`), each
    stage once the one before is up, so that no node misses the first cycle.
    :meth:`wait` runs until the source has run its cycles. Leaving stops the
    nodes with SIGINT in reverse order, the recorder last, and writes
    ``config.json`` (the run, and every node's command, parameters and exit
    status) beside the bag, also when the run failed.
    """

    def __init__(self, plan: GraphPlan, start_timeout_s: float = 60.0, stall_timeout_s: float = 30.0) -> None:
        self.plan = plan
        self.start_timeout_s = start_timeout_s
        """Longest wait for a node to come up, and for the recorder to hear it."""
        self.stall_timeout_s = stall_timeout_s
        """Longest the run waits for the next engine cycle before it gives up."""
        self.nodes: dict[str, NodeRecord] = {}
        """The started nodes by name, in start order."""
        self._stack = contextlib.ExitStack()
        self._context = Context()
        self._watch: GraphWatch | None = None
        self._source_finished = False

    @property
    def seconds(self) -> float:
        """Time from the first engine cycle this runner received to the last one."""
        watch = self.watch
        return 0.0 if watch.first_cycle_s is None else watch.last_cycle_s - watch.first_cycle_s

    @property
    def watch(self) -> GraphWatch:
        """The runner's view of the graph (progress, parameters)."""
        assert self._watch is not None, "enter the run first"
        return self._watch

    def process(self, name: str) -> subprocess.Popen:
        """The process of node ``name``."""
        return self.nodes[name].process

    @property
    def deaths(self) -> dict[str, int]:
        """Nodes that exited early -> the newest engine cycle when they did."""
        return {name: record.died_at_cycle for name, record in self.nodes.items()
                if record.died_at_cycle is not None}

    def __enter__(self) -> RigRun:
        make_run_dir(self.plan.run_dir)
        rclpy.init(context=self._context)
        self._watch = GraphWatch(self._context, self.plan.config.namespace)
        try:
            for stage in self.plan.stages:
                self._start(stage)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def _start(self, stage: tuple[NodeLaunch, ...]) -> None:
        """Start one stage and wait until it is up. Before a source or an engine, which may make the first
        cycle, the recorder hears every publisher and the runner listens, unless the source holds its first cycle
        for the runner's subscription: then the runner subscribes once it has the source's parameters, so that even
        a short run is asked for them before it ends."""
        cycling = {node.role for node in stage} & {Role.SOURCE, Role.MABX}
        holds = any(node.waits_for_subscribers for node in stage)
        if cycling:
            self._wait_recorder_hears_all()
            if not holds:
                self.watch.listen()
        self._wait_up([self._spawn(launch) for launch in stage])
        if holds:
            self.watch.listen()

    def kill(self, name: str, kill_signal: int = signal.SIGKILL, timeout_s: float = 10.0) -> int:
        """Kill node ``name`` now with ``kill_signal`` (SIGKILL: a crash) and wait until it has exited; its status.

        The fault matrix's hook: the run goes on without the node, which counts
        as killed, not as died (:meth:`wait` does not stop, whichever node it
        is); :meth:`restart` starts it again. ``config.json`` lists the kill
        under the node's ``kills``.
        """
        record = self.nodes[name]
        killed_ns = time.time_ns()
        record.process.send_signal(kill_signal)
        status = record.process.wait(timeout_s)
        record.killed = True
        record.kills.append({"at_cycle": self.watch.last_cycle, "time_ns": killed_ns,
                             "signal": signal.Signals(kill_signal).name, "exit_status": status,
                             "log": str(record.log)})
        return status

    def restart(self, name: str, parameters: dict[str, object] | None = None) -> None:
        """Start node ``name`` again after :meth:`kill`, as before but with ``parameters`` changed (``{"fault": ""}``
        clears an agent's fault); return once it is up, its output in ``logs/<name>.<kills>.log``.

        Up means its own endpoints in the graph: those of the killed process,
        which DDS lists for a while after a SIGKILL, do not count.
        """
        record = self.nodes[name]
        if not record.killed:
            raise ValueError(f"{name} is running: kill it first (RigRun.kill)")
        stale = self.watch.endpoint_gids(record.launch)
        launch = dataclasses.replace(record.launch, parameters={**record.launch.parameters, **(parameters or {})})
        self._wait_up([self._spawn(launch, f"{name}.{len(record.kills)}")], stale)

    def _spawn(self, launch: NodeLaunch, log_name: str | None = None) -> NodeRecord:
        """Start ``launch``'s process, its output into ``logs/<log_name or name>.log``."""
        if launch.waits_for_subscribers:
            # It starts cycling once every node before it and this runner subscribe (see _start).
            runner = 0 if self.watch.listening else 1   # this runner's subscription, made once it is up
            launch = dataclasses.replace(launch, parameters={
                "min_subscribers": self.watch.subscriber_count(ENGINE_CYCLE_TOPIC) + runner, **launch.parameters})
        command = command_line(launch, self.plan.params_file, self.plan.config.namespace)
        log = log_path(self.plan, log_name or launch.name)
        realtime = self.plan.config.clock == "realtime"   # in lockstep every node must keep pace alike
        nice = BACKGROUND_NICE if realtime and launch.role in BACKGROUND_ROLES else 0
        critical = realtime and launch.role in CYCLE_CRITICAL_ROLES
        process = self._stack.enter_context(running(command, log, nice, CYCLE_CRITICAL_PRIORITY if critical else 0))
        earlier = self.nodes.get(launch.name)
        record = self.nodes[launch.name] = NodeRecord(launch, command, process, log,
                                                      kills=earlier.kills if earlier else [])
        return record

    def _wait_up(self, records: list[NodeRecord], stale: frozenset[tuple[int, ...]] = frozenset()) -> None:
        """Wait until the nodes are in the graph with their endpoints (not those in ``stale``, see
        :meth:`GraphWatch.is_up`); read their parameters. A node refuses a parameter it does not have itself
        (exit status 2, ``h2df_common.graph.check_parameters``): its log's tail then says which."""
        deadline = time.monotonic() + self.start_timeout_s
        waiting = list(records)
        while waiting:
            for record in waiting:
                if record.process.poll() is not None:
                    raise NodeDied(f"{record.launch.name} exited with status {record.process.returncode} while "
                                   f"starting; its log: {record.log}\n{_tail(record.log)}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"{', '.join(r.launch.name for r in waiting)} did not come up within "
                                   f"{self.start_timeout_s} s; see {self.plan.run_dir / LOG_DIR}")
            waiting = [record for record in waiting if not self.watch.is_up(record.launch, stale)]
            time.sleep(0.02)
        for record in records:
            record.parameters = self.watch.parameters(record.launch.name)

    def _wait_recorder_hears_all(self) -> None:
        """Wait until the recorder's subscriptions matched every publisher the graph lists on its topics (as its
        status on /diagnostics says); nothing to wait for without a running recorder."""
        if not any(record.launch.role is Role.RECORDER and not record.killed for record in self.nodes.values()):
            return
        deadline = time.monotonic() + self.start_timeout_s
        while (unmatched := self.watch.recorder_unmatched()) != {}:
            if time.monotonic() > deadline:
                raise TimeoutError(f"the recorder did not hear every publisher within {self.start_timeout_s} s "
                                   f"({describe_unmatched(unmatched)}); see {self.plan.run_dir / LOG_DIR}")
            time.sleep(0.02)

    def wait(self, until_cycle: int | None = None, progress: bool = True) -> None:
        """Run until the source has run its cycles (or until engine cycle ``until_cycle`` has passed).

        Raises :class:`NodeDied` when a node other than an agent exits early
        and ``TimeoutError`` when no engine cycle came for ``stall_timeout_s``.
        """
        watch = self.watch
        last_count, last_progress_s = watch.cycles_seen, time.monotonic()
        with tqdm(total=self.plan.cycles or None, initial=watch.cycles_seen, unit="cycle", desc="rig",
                  disable=None if progress else True, leave=False, mininterval=0.5) as bar:
            while not self._source_finished:
                time.sleep(0.05)
                bar.update(watch.cycles_seen - bar.n)
                self._check_processes(bar)
                if watch.cycles_seen != last_count:
                    last_count, last_progress_s = watch.cycles_seen, time.monotonic()
                elif not self._source_finished and time.monotonic() - last_progress_s > self.stall_timeout_s:
                    raise TimeoutError(f"no engine cycle for {self.stall_timeout_s} s after cycle {watch.last_cycle}; "
                                       f"see the logs in {self.plan.run_dir / LOG_DIR}")
                if until_cycle is not None and (watch.last_cycle or 0) >= until_cycle:
                    return

    def _check_processes(self, bar: tqdm) -> None:
        for name, record in self.nodes.items():
            status = record.process.poll()
            if status is None or record.died_at_cycle is not None or record.killed:
                continue
            if record.launch.exits_when_done and status == 0:
                self._finish()
                continue
            record.died_at_cycle = self.watch.last_cycle if self.watch.last_cycle is not None else -1
            where = f"{name} exited with status {status} at cycle {self.watch.last_cycle}; its log: {record.log}"
            if record.launch.role is not Role.AGENT:
                raise NodeDied(where)
            bar.write(f"warning: {where}; the selector goes on without it")

    def _finish(self) -> None:
        """The source is done: wait for the selector's answer to the last cycle and for the recorder to have made
        safe what this runner saw (its status, after each flush), then let wait() return."""
        if self._source_finished:
            return
        watch = self.watch
        deadline = time.monotonic() + DRAIN_TIMEOUT_S
        while (watch.last_cycle is not None and (watch.last_answered or -1) < watch.last_cycle
               and time.monotonic() < deadline):
            time.sleep(0.02)
        while not self._recorded_all_seen() and time.monotonic() < deadline:
            time.sleep(0.02)
        self._source_finished = True

    def _recorded_all_seen(self) -> bool:
        """Whether the recorder's bag holds as many engine cycles and decisions as this runner received."""
        recorder = self.nodes[self.plan.names(Role.RECORDER)[0]]
        if recorder.killed:
            return True   # it writes nothing more
        seen = {ENGINE_CYCLE_TOPIC: self.watch.cycles_seen, SELECTOR_STATUS_TOPIC: self.watch.statuses_seen}
        return all((self.watch.recorded(topic) or 0) >= count for topic, count in seen.items()
                   if topic in recorder.launch.subscribes)

    def __exit__(self, *exc_info) -> None:
        try:
            with self._stack:   # then the logs (and every process, should stopping them be interrupted)
                # SIGINT to each node, the last started first, the recorder last; a restarted node in its place
                # (stopped first, it would still be busy with the others' messages when rclpy shuts down under it)
                for record in reversed(self.nodes.values()):
                    stop(record.process)
        finally:
            self._write_config()
            if self._watch is not None:
                self._watch.close()
            rclpy.try_shutdown(context=self._context)

    def _write_config(self) -> None:
        write_config(self.plan, {name: node_entry(r.launch, r.command, r.parameters, r.process.returncode,
                                                  died_at_cycle=r.died_at_cycle, killed=r.killed, kills=r.kills)
                                 for name, r in self.nodes.items()}, STARTED_BY)


def _tail(log: pathlib.Path, lines: int = 5) -> str:
    """The last ``lines`` lines of a log, indented."""
    text = log.read_text(errors="replace").strip().splitlines() if log.is_file() else []
    return "\n".join("    " + line for line in text[-lines:])
