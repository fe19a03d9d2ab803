"""A small process runner for installs without ros2 launch (launch is not on PyPI).

``skipvla run CONFIG`` and the test fixture use it: each node a separate process with the environment of
:mod:`skipvla_ros.rosenv` and a ROS params file, started in order, each waited for until it is up (its node
name appears in the ROS graph), SIGINT/SIGTERM forwarded, and every process stopped at the end. No
orphan is left in any case: each child asks the kernel for SIGTERM when its parent dies
(``PR_SET_PDEATHSIG``), so even a runner killed with SIGKILL takes its nodes with it.

The params file is a standard ROS 2 one; its top-level keys are node names, which are also the
executable names, so ``launch/skipvla.launch.py`` reads the same file on a real ROS install.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from skipvla_ros import rosenv

_PR_SET_PDEATHSIG = 1


def die_with_parent() -> None:
    """Ask the kernel for SIGTERM when the parent process dies (call it in the child)."""
    libc = ctypes.CDLL("libc.so.6", use_errno=True)
    libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


def _child_setup() -> None:  # runs in a node process between fork and exec
    die_with_parent()
    os.setpgid(0, 0)  # own process group: a terminal's Ctrl-C reaches the runner only, which forwards it


def read_params(path: Path) -> dict:
    with open(path) as f:
        data = yaml.safe_load(f) or {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: a ROS params file maps node names to their parameters")
    return data


def node_params(params_file: str, node: str) -> dict:
    """The ``ros__parameters`` of ``node`` in a ROS params file (a name in config/ or a path); {} if none."""
    return read_params(rosenv.config_path(params_file)).get(node, {}).get("ros__parameters", {})


def node_names(path: Path) -> list[str]:
    """Node names of a params file in file order, without the ``/**`` wildcard section."""
    return [name.lstrip("/") for name in read_params(path) if name not in ("/**", "**")]


@dataclass
class NodeProcess:
    name: str
    process: subprocess.Popen
    log_path: Path | None = None
    started: float = field(default_factory=time.monotonic)

    def alive(self) -> bool:
        return self.process.poll() is None


class Graph:
    """A set of node processes in one ROS domain.

    ``params_file``: the ROS params file all nodes read. ``overrides``: extra parameters per node name,
    written to a second params file that is passed after the first (so it wins).
    ``log_dir``: a file per node with its output; None sends it to this process's stdout/stderr.
    """

    def __init__(self, params_file: str | Path, domain_id: int | None = None, log_dir: str | Path | None = None,
                 overrides: dict[str, dict] | None = None):
        self.params_file = rosenv.config_path(str(params_file))
        self.env = rosenv.ros_environment(domain_id)
        self.domain_id = int(self.env["ROS_DOMAIN_ID"])
        self.log_dir = Path(log_dir) if log_dir else None
        self.overrides = dict(overrides or {})
        self.nodes: dict[str, NodeProcess] = {}
        self._tmp = tempfile.TemporaryDirectory(prefix="skipvla_run_")
        self._probe = None

    # ---- processes ----
    def _params_args(self, name: str) -> list[str]:
        args = ["--params-file", str(self.params_file)]
        if name in self.overrides:
            path = Path(self._tmp.name) / f"{name}.override.yaml"
            path.write_text(yaml.safe_dump({name: {"ros__parameters": self.overrides[name]}}))
            args += ["--params-file", str(path)]
        return args

    def start(self, name: str, executable: str | None = None, params: dict | None = None,
              wait: bool = True, timeout: float = 60.0) -> NodeProcess:
        """Start node ``name`` (module ``skipvla_ros.nodes.<executable or name>``) and wait until it is up."""
        if params:
            self.overrides[name] = {**self.overrides.get(name, {}), **params}
        module = f"skipvla_ros.nodes.{executable or name}"
        cmd = [sys.executable, "-m", module, "--ros-args", "-r", f"__node:={name}", *self._params_args(name)]
        out = None
        log_path = None
        if self.log_dir:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            log_path = self.log_dir / f"{name}.log"
            out = open(log_path, "ab")
        proc = subprocess.Popen(cmd, env=self.env, stdout=out, stderr=subprocess.STDOUT if out else None,
                                preexec_fn=_child_setup)
        if out:
            out.close()
        node = NodeProcess(name, proc, log_path)
        self.nodes[name] = node
        if wait:
            self.wait_until_up(name, timeout)
        return node

    def start_all(self, names: list[str] | None = None, timeout: float = 60.0) -> None:
        names = names or node_names(self.params_file)
        for name in names:  # all at once, then wait: imports (torch) dominate start-up
            self.start(name, wait=False)
        for name in names:
            self.wait_until_up(name, timeout)

    def stop(self, name: str, timeout: float = 10.0) -> int | None:
        """SIGINT (a clean rclpy shutdown), then SIGTERM, then SIGKILL. Returns the exit code."""
        node = self.nodes.pop(name, None)
        if node is None:
            return None
        for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 3.0), (signal.SIGKILL, 3.0)):
            if node.process.poll() is not None:
                break
            try:
                os.killpg(node.process.pid, sig)
            except ProcessLookupError:
                break
            try:
                node.process.wait(wait)
            except subprocess.TimeoutExpired:
                continue
        # Helpers a node started in its group (e.g. a render worker) go with it.
        try:
            os.killpg(node.process.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        return node.process.returncode

    def kill(self, name: str) -> None:
        """SIGKILL, for fault injection: the node gets no chance to clean up."""
        node = self.nodes.pop(name)
        try:
            os.killpg(node.process.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        node.process.wait(5)

    def stop_all(self) -> dict[str, int | None]:
        codes = {name: self.stop(name) for name in reversed(list(self.nodes))}
        if self._probe is not None:
            self._probe.close()
            self._probe = None
        return codes

    def crashed(self) -> dict[str, int]:
        return {n.name: n.process.returncode for n in self.nodes.values() if not n.alive()}

    # ---- readiness ----
    def _graph_probe(self):
        if self._probe is None:
            self._probe = _GraphProbe(self.domain_id)
        return self._probe

    def wait_until_up(self, name: str, timeout: float = 60.0) -> None:
        node = self.nodes[name]
        deadline = time.monotonic() + timeout
        probe = self._graph_probe()
        while time.monotonic() < deadline:
            if not node.alive():
                raise RuntimeError(f"node {name} exited with code {node.process.returncode} while starting"
                                   + (f"; see {node.log_path}" if node.log_path else ""))
            if name in probe.node_names():
                return
            time.sleep(0.1)
        raise TimeoutError(f"node {name} not up after {timeout:.0f} s")

    def client(self, name: str = "skipvla_client"):
        """An in-process :class:`~skipvla_ros.client.RosClient` in this graph's domain (a context manager)."""
        from skipvla_ros.client import RosClient

        return RosClient(self.domain_id, name)

    def logs(self, tail: int = 4000) -> str:
        """The end of each node's log file (for a failed test or run)."""
        if not self.log_dir or not self.log_dir.is_dir():
            return ""
        return "\n".join(f"----- {p.name} -----\n{p.read_text(errors='replace')[-tail:]}"
                         for p in sorted(self.log_dir.glob("*.log")))

    def __enter__(self) -> "Graph":
        return self

    def __exit__(self, *exc) -> None:
        self.stop_all()
        rosenv.release_domain_id(self.domain_id)
        self._tmp.cleanup()


class _GraphProbe:
    """A private rclpy context in the graph's domain that only looks at node names."""

    def __init__(self, domain_id: int):
        import rclpy
        from rclpy.context import Context
        from rclpy.signals import SignalHandlerOptions

        rosenv.prepare_client(domain_id)
        self.context = Context()
        # No rclpy signal handlers here: the runner (or pytest) keeps its own.
        rclpy.init(context=self.context, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node("skipvla_runner_probe", context=self.context)

    def node_names(self) -> set[str]:
        return set(self.node.get_node_names())

    def close(self) -> None:
        self.node.destroy_node()
        self.context.try_shutdown()


def run(params_file: str, nodes: list[str] | None = None, domain_id: int | None = None,
        log_dir: str | None = None, duration: float | None = None) -> int:
    """``skipvla run``: start the nodes of ``params_file`` (or ``nodes``), wait until SIGINT/SIGTERM, the
    given duration, or a node's exit; stop them all. Returns 0, or 1 when a node died on its own."""
    path = rosenv.config_path(params_file)
    unknown = sorted(set(nodes or ()) - set(node_names(path)))
    if unknown:   # it would run on its defaults alone (yam_driver's: the real arm on can0)
        raise ValueError(f"--nodes {', '.join(unknown)}: not in {path} (its nodes: {', '.join(node_names(path))})")
    stop = {"signal": None}

    def on_signal(signum, _frame):
        stop["signal"] = signum

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    graph = Graph(params_file, domain_id=domain_id, log_dir=log_dir)
    code = 0
    try:
        print(f"[skipvla run] ROS_DOMAIN_ID={graph.domain_id} params={graph.params_file}", flush=True)
        graph.start_all(nodes)
        print(f"[skipvla run] up: {', '.join(graph.nodes)}", flush=True)
        deadline = time.monotonic() + duration if duration else None
        while stop["signal"] is None and (deadline is None or time.monotonic() < deadline):
            dead = graph.crashed()
            if dead:
                print(f"[skipvla run] node(s) exited: {dead}; stopping the rest", flush=True)
                code = 1
                break
            time.sleep(0.2)
    finally:
        codes = graph.stop_all()
        graph.__exit__(None, None, None)
        for s, handler in old.items():
            signal.signal(s, handler)
        print(f"[skipvla run] stopped: {codes}", flush=True)
    return code
