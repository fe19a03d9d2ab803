"""``skipvla run``: nodes start as processes, SIGINT stops them all, and no process outlives the runner,
even when the runner is killed with SIGKILL."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from skipvla_ros import rosenv


def descendants(pid: int) -> set[int]:
    out, todo = set(), [pid]
    while todo:
        p = todo.pop()
        try:
            with open(f"/proc/{p}/task/{p}/children") as f:
                kids = [int(k) for k in f.read().split()]
        except FileNotFoundError:
            continue
        out.update(kids)
        todo.extend(kids)
    return out


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


def start_runner(tmp_path):
    domain = rosenv.free_domain_id()
    cmd = [sys.executable, "-m", "skipvla_ros.cli", "run", "sim.yaml", "--nodes", "sim_arm",
           "--domain-id", str(domain), "--log-dir", str(tmp_path)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 90
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if "[skipvla run] up:" in line:
            break
        if time.monotonic() > deadline:
            break
    assert any("up: sim_arm" in line for line in lines), "".join(lines)
    time.sleep(2.0)  # the render worker of sim_arm is a grandchild: let it start
    return proc, domain


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL])
def test_runner_leaves_no_orphans(tmp_path, sig):
    proc, domain = start_runner(tmp_path)
    try:
        children = descendants(proc.pid)
        assert len(children) >= 2, "sim_arm and its render worker expected"
        proc.send_signal(sig)
        proc.wait(30)
        if sig == signal.SIGINT:
            assert proc.returncode == 0
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and any(alive(p) for p in children):
            time.sleep(0.2)
        assert not [p for p in children if alive(p)], "processes outlived the runner"
    finally:
        if proc.poll() is None:
            proc.kill()
        rosenv.release_domain_id(domain)


def test_a_node_thread_that_publishes_as_the_context_shuts_down_ends_quietly(monkeypatch):
    """rosnode.start_thread: Ctrl-C shuts the context down before destroy_node stops a node's threads, and a
    publish in that window raises RCLError ("publisher's context is invalid"): not an error then. While the
    context is up, an error still reaches the thread excepthook."""
    import threading

    import rclpy
    from rclpy.signals import SignalHandlerOptions
    from std_msgs.msg import String

    from skipvla_ros import rosnode

    errors = []
    monkeypatch.setattr(threading, "excepthook", lambda args: errors.append(args.exc_value))
    monkeypatch.setenv("ROS_DOMAIN_ID", str(rosenv.free_domain_id()))
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("shutdown_probe")
    publisher = node.create_publisher(String, "shutdown_probe", 1)

    def fail():
        raise ValueError("a bug")

    rosnode.start_thread(fail, "bug").join(5)
    assert [type(e) for e in errors] == [ValueError]
    rclpy.shutdown()
    rosnode.start_thread(lambda: publisher.publish(String(data="late")), "late").join(5)
    assert [type(e) for e in errors] == [ValueError]
    node.destroy_node()


def test_the_packages_python_logging_reaches_the_node_logger():
    import logging

    from skipvla_ros import rosnode

    class Logger:
        def __init__(self):
            self.lines = []

        def __getattr__(self, level):
            return lambda text: self.lines.append((level, text))

    node_logger = Logger()
    handler = rosnode.log_package_to(node_logger)
    try:
        log = logging.getLogger("skipvla_ros.standins.expert")
        log.debug("not shown")
        log.info("replans: %s", "no plan")
        log.warning("holds")
        logging.getLogger("lerobot").warning("not ours")
        assert node_logger.lines == [("info", "standins.expert: replans: no plan"),
                                     ("warning", "standins.expert: holds")]
    finally:
        package = logging.getLogger(rosnode.PACKAGE_LOGGER)
        package.removeHandler(handler)
        package.propagate = True
        package.setLevel(logging.NOTSET)


def test_every_yields_while_running_and_skips_missed_periods():
    import time

    from skipvla_ros import rosnode

    passes = []
    for _ in rosnode.every(0.001, lambda: len(passes) < 3):
        passes.append(time.perf_counter())
        if len(passes) == 1:
            time.sleep(0.05)   # 50 periods late: the next pass starts at once, then one period apart
    assert len(passes) == 3
    assert passes[2] - passes[1] >= 0.0009


def test_every_wakes_at_once_and_keeps_its_schedule():
    import threading
    import time

    from skipvla_ros import rosnode

    wake, passes = threading.Event(), []
    threading.Timer(0.05, wake.set).start()
    for _ in rosnode.every(0.5, lambda: len(passes) < 3, wake):
        passes.append(time.perf_counter())
    assert 0.04 < passes[1] - passes[0] < 0.3        # woken, not at the next period
    assert 0.45 < passes[2] - passes[0] < 0.8        # the scheduled pass where it was due
    assert not wake.is_set()


def test_a_graph_in_a_found_domain_leaves_no_domain_id_behind(monkeypatch):
    """A graph whose domain was found free (and locked) and its in-process client do not export that id as
    the caller's own: the next graph of the process, after the first released its lock, finds one of its own
    instead of taking the released id up unlocked."""
    from skipvla_ros.runner import Graph

    monkeypatch.delenv("ROS_DOMAIN_ID", raising=False)
    with Graph("sim.yaml") as first:
        with first.client("domain_probe"):
            pass
        first._graph_probe()
    assert "ROS_DOMAIN_ID" not in os.environ
    assert first.domain_id not in rosenv._held_locks
    with Graph("sim.yaml") as second:
        assert second.domain_id in rosenv._held_locks
