"""The launcher: start the node graph as separate processes, record it, stop it cleanly.

There is no ros2 launch here, so this module does its job: one process per node
through its entry point, a private DDS domain, lifecycle transitions once every
expected publisher and subscriber has been discovered, progress, and a clean
SIGINT shutdown. A node that dies is reported with its last output, the rest are
stopped, and what was recorded is kept.

Recording is the ``bag_recorder`` node's, in its own process like any other: it
starts first, the graph is activated only once its counts status on
``/diagnostics`` shows every publisher matched, and it is stopped last (SIGINT:
it finalises the bag). The counts of the run are the finalised
``metadata.yaml``'s; if the recorder died or had to be killed, the bag is
recovered first (:func:`hydraulic_ftc.bag.recover.recover`) and the counts are
what was recovered.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from hydraulic_ftc.config import Config
from hydraulic_ftc.errors import HydraulicFtcError
from hydraulic_ftc.topics import (
    CHAMBER_PRESSURES,
    JOINT_STATES,
    OBSERVER_STATES,
    REFERENCE,
    RUN_TOPICS,
    VALVE_COMMAND,
)

NODES = ("ftc_observer", "ftc_controller", "trajectory_generator", "plant_simulator")  # activation order
LAUNCHER_NODE = "hydraulic_ftc_launcher"
RECORDER = "bag_recorder"
RECORDER_STATUS = f"{RECORDER}: counts"  # nodes/bag_recorder.py's STATUS_NAME (not imported: it imports rclpy)
RECORDER_STATUS_PERIOD_S = 0.1  # how soon the launcher sees a lockstep run complete [s]
RECORDER_STOP_S = 30.0  # finalising writes the index and metadata.yaml: seconds for a long run [s]
DIAGNOSTICS = "/diagnostics"

# (topic, publisher, subscribers) the loop needs before the plant may start.
EDGES: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    (JOINT_STATES.name, "plant_simulator", ("ftc_observer", "ftc_controller")),
    (CHAMBER_PRESSURES.name, "plant_simulator", ("ftc_observer", "ftc_controller")),
    (OBSERVER_STATES.name, "ftc_observer", ("ftc_controller",)),
    (REFERENCE.name, "trajectory_generator", ("ftc_controller",)),
    (VALVE_COMMAND.name, "ftc_controller", ("plant_simulator",)),
)
CLOCK_EDGE = ("/clock", "plant_simulator", ("trajectory_generator",))


# Runs before each node's command, then execs it: the kernel sends SIGINT to the node when the launcher dies
# (SIGKILL included), so no node and no recorder outlives it (prctl's PR_SET_PDEATHSIG survives execve).
# A wrapper and not Popen's preexec_fn, which is not safe in a process with threads (DDS has several).
_PARENT_DEATH_SIGINT = """
import ctypes, os, signal, sys
if ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGINT), 0, 0, 0) != 0:  # PR_SET_PDEATHSIG = 1
    sys.exit(f"cannot set the parent-death signal: {os.strerror(ctypes.get_errno())}")
if os.getppid() != int(sys.argv[1]):  # the launcher died before prctl took effect
    sys.exit(1)
for s in (signal.SIGINT, signal.SIGPIPE, signal.SIGXFSZ):  # Python's start-up changed them; exec keeps "ignored"
    signal.signal(s, signal.SIG_DFL)
try:
    os.execvp(sys.argv[2], sys.argv[2:])
except OSError as exc:
    sys.exit(f"cannot run {sys.argv[2]!r}: {exc.strerror}")
"""


class LaunchError(HydraulicFtcError):
    """The graph could not be started, or a node died while it ran."""


def default_domain_id() -> int:
    """A domain unlikely to be shared: 100-199 from the process id (valid DDS domains are 0-232)."""
    return 100 + os.getpid() % 100


@dataclass(frozen=True)
class Replacement:
    """A process that stands in for one of NODES, e.g. a hardware driver in place of the plant.

    ``node_name`` is the ROS node name it runs as; ``managed`` says whether it
    offers lifecycle services (an unmanaged one starts publishing on its own).
    """

    command: list[str]
    node_name: str
    managed: bool = False


@dataclass
class NodeProcess:
    """One node's process and its log."""

    name: str
    proc: subprocess.Popen[bytes]
    log_path: Path

    def tail(self, lines: int = 15) -> str:
        try:
            text = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(text[-lines:])


def _signal_group(proc: subprocess.Popen[bytes], signum: int) -> None:
    try:
        os.killpg(proc.pid, signum)  # start_new_session: the group id is the process id
    except ProcessLookupError:
        pass  # exited (and reaped) meanwhile


def _executable(name: str) -> str:
    beside = Path(sys.executable).parent / name
    found = str(beside) if beside.exists() else shutil.which(name)
    if not found:
        raise LaunchError(
            f"entry point '{name}' not found next to {sys.executable} nor on PATH; is the package installed?"
        )
    return found


@dataclass
class LaunchResult:
    counts: dict[str, int]
    diagnostics: dict[str, dict[str, str]]  # status name -> key/values (+ level, message) of the last report
    failed: str | None  # which node died, if any
    wall_s: float  # the whole launch, start-up and shutdown included
    run_s: float  # from activating the plant to the end of the run
    bag_note: str = ""  # how the bag was closed when not by a clean finalisation (recovered, ...)


class GraphLauncher:
    """Runs the four nodes (and optionally a replacement for the plant) on one private domain."""

    def __init__(
        self,
        cfg: Config,
        config_path: Path,
        mode: str,
        duration: float,
        out_dir: Path,
        domain_id: int,
        replacements: dict[str, Replacement] | None = None,
        progress: Callable[[float, float], None] | None = None,
        log: Callable[[str], None] = print,
    ) -> None:
        self.cfg = cfg
        self.config_path = config_path
        self.mode = mode
        self.duration = duration
        self.out_dir = out_dir
        self.domain_id = domain_id
        self.replacements = replacements or {}
        self.progress = progress
        self.log = log
        self.lockstep = mode == "lockstep"
        self.samples = round(duration / cfg.model.dt)
        self.procs: dict[str, NodeProcess] = {}
        self.recorder: NodeProcess | None = None
        self.diagnostics: dict[str, dict[str, str]] = {}
        self._diag_lock = threading.Lock()

    # -- processes ---------------------------------------------------------
    def _env(self) -> dict[str, str]:
        env = dict(os.environ)
        env["ROS_DOMAIN_ID"] = str(self.domain_id)
        env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        env["PYTHONUNBUFFERED"] = "1"
        return env

    def ros_name(self, role: str) -> str:
        return self.replacements[role].node_name if role in self.replacements else role

    def managed(self, role: str) -> bool:
        return self.replacements[role].managed if role in self.replacements else True

    def _command(self, name: str) -> list[str]:
        if name in self.replacements:
            return list(self.replacements[name].command)
        cmd = [_executable(name), "--ros-args", "--params-file", str(self.config_path)]
        cmd += ["-p", f"mode:={self.mode}", "-p", "autostart:=false"]
        if self.lockstep:
            cmd += ["-p", "use_sim_time:=true"]
            if name == "plant_simulator":
                cmd += ["-p", f"max_samples:={self.samples}"]
        return cmd

    @property
    def bag_dir(self) -> Path:
        return self.out_dir / "bag"

    def recorded_topics(self) -> list[str]:
        return [t.name for t in RUN_TOPICS] + [DIAGNOSTICS] + (["/clock"] if self.lockstep else [])

    def _recorder_command(self) -> list[str]:
        return [
            _executable(RECORDER),
            "--ros-args",
            "-p",
            f"output:={self.bag_dir}",
            "-p",
            f"topics:=[{', '.join(self.recorded_topics())}]",
            "-p",
            f"status_period:={RECORDER_STATUS_PERIOD_S}",
        ]

    def _spawn(self, name: str, command: list[str]) -> NodeProcess:
        logs = self.out_dir / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        log_path = logs / f"{name}.log"
        with log_path.open("wb") as out:
            proc = subprocess.Popen(
                [sys.executable, "-I", "-S", "-c", _PARENT_DEATH_SIGINT, str(os.getpid()), *command],
                stdout=out,
                stderr=subprocess.STDOUT,
                env=self._env(),
                start_new_session=True,  # our Ctrl-C is ours; each node gets its SIGINT from us
            )
        return NodeProcess(name, proc, log_path)

    def start_recorder(self) -> None:
        self.recorder = self._spawn(RECORDER, self._recorder_command())

    def start_processes(self) -> None:
        for name in NODES:
            self.procs[name] = self._spawn(name, self._command(name))

    def dead(self) -> NodeProcess | None:
        for p in [*self.procs.values(), *([self.recorder] if self.recorder else [])]:
            if p.proc.poll() is not None:
                return p
        return None

    def _raise_if_dead(self) -> None:
        p = self.dead()
        if p is not None:
            raise LaunchError(f"node '{p.name}' exited with code {p.proc.returncode}; its last output:\n{p.tail()}")

    def stop_processes(self, timeout: float = 5.0) -> list[str]:
        """SIGINT every node's process group, wait, SIGKILL what is left; returns the names that had to be killed.

        The group, not the process: a replacement started through a wrapper (``bash -c``, ``ros2 run``) runs its
        node as a child, and each process was started in a session, hence a group, of its own.
        """
        for p in self.procs.values():
            if p.proc.poll() is None:
                _signal_group(p.proc, signal.SIGINT)
        killed = []
        deadline = time.monotonic() + timeout
        for p in self.procs.values():
            try:
                p.proc.wait(max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                _signal_group(p.proc, signal.SIGKILL)
                p.proc.wait()
                killed.append(p.name)
        return killed

    def stop_recorder(self) -> tuple[dict[str, int], str]:
        """SIGINT the recorder and wait for the finalised bag; recover it if the recorder failed.

        Returns the per-topic counts of the bag on disk and a note on how it was closed ('' when the
        recorder finalised it).
        """
        from hydraulic_ftc.bag.errors import BagError
        from hydraulic_ftc.bag.metadata import message_counts
        from hydraulic_ftc.bag.recover import recover

        rec = self.recorder
        if rec is None:
            return {}, "no recorder was started"
        note = ""
        if rec.proc.poll() is None:
            rec.proc.send_signal(signal.SIGINT)
            try:
                rec.proc.wait(RECORDER_STOP_S)
            except subprocess.TimeoutExpired:
                rec.proc.kill()
                rec.proc.wait()
                note = f"the recorder did not finalise the bag within {RECORDER_STOP_S:g} s and was killed"
        if not note and rec.proc.returncode != 0:
            note = f"the recorder exited with code {rec.proc.returncode}"
        if not self.bag_dir.is_dir():
            return {}, note or "the recorder wrote no bag"
        try:
            if note:
                report = recover(self.bag_dir)
                if report.complete:
                    note += "; the bag was finalised all the same"
                else:
                    note += f"; recovered {report.message_count} messages from {report.chunks} intact chunks"
            return message_counts(self.bag_dir), note
        except (BagError, OSError) as exc:
            return {}, f"{note}; the bag could not be read: {exc}" if note else f"the bag could not be read: {exc}"

    # -- the launcher's own node ---------------------------------------------
    def _on_diagnostics(self, msg) -> None:  # type: ignore[no-untyped-def]
        with self._diag_lock:
            for s in msg.status:
                values = {kv.key: kv.value for kv in s.values}
                values["level"] = {0: "OK", 1: "WARN", 2: "ERROR", 3: "STALE"}.get(
                    ord(s.level) if isinstance(s.level, bytes) else int(s.level), "?"
                )
                values["message"] = s.message
                self.diagnostics[s.name] = values

    def _wait(
        self, what: str, ready: Callable[[], bool], timeout: float, missing: Callable[[], object] | None = None
    ) -> None:
        deadline = time.monotonic() + timeout
        while not ready():
            self._raise_if_dead()
            if time.monotonic() > deadline:
                detail = f"; missing: {missing()}" if missing is not None else ""
                raise LaunchError(f"timed out after {timeout:g} s waiting for {what}{detail}")
            time.sleep(0.02)

    def _edges_discovered(self, node) -> list[str]:  # type: ignore[no-untyped-def]
        """The expected (topic, publisher -> subscriber) edges not yet visible in the graph."""
        edges = list(EDGES) + ([CLOCK_EDGE] if self.lockstep else [])
        missing = []
        for topic, pub_role, sub_roles in edges:
            pub, subs = self.ros_name(pub_role), [self.ros_name(r) for r in sub_roles]
            pubs = {e.node_name for e in node.get_publishers_info_by_topic(topic)}
            subs_seen = {e.node_name for e in node.get_subscriptions_info_by_topic(topic)}
            if pub not in pubs:
                missing.append(f"{topic}: publisher {pub}")
            missing += [f"{topic}: subscriber {s}" for s in subs if s not in subs_seen]
        return missing

    def _transition(self, clients, name: str, transition_id: int, label: str) -> None:  # type: ignore[no-untyped-def]
        from lifecycle_msgs.srv import ChangeState

        client = clients[name]
        self._wait(f"{name}'s lifecycle service", lambda: client.service_is_ready(), 30.0)
        request = ChangeState.Request()
        request.transition.id = transition_id
        future = client.call_async(request)
        self._wait(f"{name} to {label}", future.done, 30.0)
        if not future.result().success:
            raise LaunchError(f"node '{name}' refused to {label}; its last output:\n{self.procs[name].tail()}")

    def run(self) -> LaunchResult:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from lifecycle_msgs.msg import Transition
        from lifecycle_msgs.srv import ChangeState
        from rclpy.experimental import EventsExecutor
        from rclpy.signals import SignalHandlerOptions

        started = time.monotonic()
        context = rclpy.Context()
        rclpy.init(context=context, domain_id=self.domain_id, signal_handler_options=SignalHandlerOptions.NO)
        node = rclpy.create_node(LAUNCHER_NODE, context=context)
        executor = EventsExecutor(context=context)
        executor.add_node(node)
        spinner = threading.Thread(target=self._spin, args=(executor, context), daemon=True)
        node.create_subscription(DiagnosticArray, DIAGNOSTICS, self._on_diagnostics, 100)
        failed: str | None = None
        counts: dict[str, int] = {}
        note = ""
        try:
            spinner.start()
            self.start_recorder()
            # Nothing may publish before the recorder exists: an unmanaged driver publishes as soon as it starts.
            self._wait(
                f"{RECORDER} to start recording", lambda: self._recorder_status().get("recording") == "True", 60.0
            )
            self.start_processes()
            names = {self.ros_name(r) for r in NODES}
            self._wait(
                "every node to appear",
                lambda: names <= {n for n, _ in node.get_node_names_and_namespaces()},
                60.0,
            )
            managed = [r for r in NODES if self.managed(r)]
            clients = {r: node.create_client(ChangeState, f"/{self.ros_name(r)}/change_state") for r in managed}
            for role in managed:
                self._transition(clients, role, Transition.TRANSITION_CONFIGURE, "configure")
            self._wait(
                "every publisher and subscriber of the loop",
                lambda: not self._edges_discovered(node),
                30.0,
                lambda: "; ".join(self._edges_discovered(node)),
            )
            self._wait(
                f"{RECORDER} to match every publisher",
                lambda: not self._unrecorded(node),
                30.0,
                lambda: ", ".join(self._unrecorded(node)),
            )
            for key, why in self._recorder_status().items():
                if key.startswith(("unmatched ", "skipped ")):
                    self.log(f"warning: {RECORDER} does not record {key.split(' ', 1)[1]}: {why}")
            for role in managed:  # the plant last: its activation starts the loop
                self._transition(clients, role, Transition.TRANSITION_ACTIVATE, "activate")
            run_start = time.monotonic()
            self._run_for()
            self.run_s = time.monotonic() - run_start
            for role in managed[::-1]:
                self._transition(clients, role, Transition.TRANSITION_DEACTIVATE, "deactivate")
            self._settle_diagnostics([self.ros_name(r) for r in managed])
        except LaunchError:
            dead = self.dead()
            failed = dead.name if dead is not None else "launcher"
            raise
        finally:
            try:
                killed = self.stop_processes()
                if killed:
                    self.log(f"had to SIGKILL: {', '.join(killed)}")
            finally:  # even on a second Ctrl-C: the bag must be finalised
                counts, note = self.stop_recorder()  # last: it records the nodes' final reports
            if note:
                self.log(f"bag: {note}")
            executor.shutdown()
            node.destroy_node()
            rclpy.try_shutdown(context=context)
            if failed is None and note:
                failed = RECORDER
            self.result = LaunchResult(
                counts,
                dict(self.diagnostics),
                failed,
                time.monotonic() - started,
                getattr(self, "run_s", float("nan")),
                note,
            )
        if failed == RECORDER:
            tail = self.recorder.tail() if self.recorder else ""
            raise LaunchError(f"{RECORDER}: {note}; its last output:\n{tail}")
        return self.result

    def _recorder_status(self) -> dict[str, str]:
        with self._diag_lock:
            return dict(self.diagnostics.get(RECORDER_STATUS, {}))

    def _unrecorded(self, node) -> list[str]:  # type: ignore[no-untyped-def]
        """Recorded topics with publishers in the graph that the recorder has not matched yet."""
        status = self._recorder_status()
        # A replacement (a driver) need not publish the simulation-only topics: only topics with publishers count.
        # A publisher the recorder cannot match (incompatible QoS) or will not record it reports itself, and the
        # run goes on without it: that is a warning, not a reason to wait.
        return [
            topic
            for topic in self.recorded_topics()
            if int(status.get(f"matched {topic}", 0)) < node.count_publishers(topic)
            and f"unmatched {topic}" not in status
            and f"skipped {topic}" not in status
        ]

    @staticmethod
    def _spin(executor, context) -> None:  # type: ignore[no-untyped-def]
        while context.ok():
            try:
                executor.spin_once(timeout_sec=0.05)
            except Exception:
                if not context.ok():
                    return
                raise

    def _run_for(self) -> None:
        if not self.lockstep:
            start = time.monotonic()
            while (elapsed := time.monotonic() - start) < self.duration:
                self._raise_if_dead()
                if self.progress:
                    self.progress(elapsed, self.duration)
                time.sleep(0.05)
            return
        # Lockstep: done when the last sample's command and controller state are in the bag.
        last_progress, last_count = time.monotonic(), -1
        while True:
            self._raise_if_dead()
            status = self._recorder_status()
            done = min(int(status.get(f"received {t.name}", 0)) for t in RUN_TOPICS)
            if self.progress:
                self.progress(done * self.cfg.model.dt, self.duration)
            if done >= self.samples:
                return
            if done != last_count:
                last_progress, last_count = time.monotonic(), done
            elif time.monotonic() - last_progress > 10.0:
                raise LaunchError(f"lockstep stalled at sample {done} of {self.samples} for 10 s; see the node logs")
            time.sleep(0.02)

    def _settle_diagnostics(self, names: list[str], timeout: float = 2.0) -> None:
        """Wait for each node's final report (sent on deactivate)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._diag_lock:
                done = all(self.diagnostics.get(f"{n}: loop", {}).get("active") == "False" for n in names)
            if done:
                return
            time.sleep(0.02)
