"""``skipvla echo`` and ``skipvla status`` (skipvla_ros/monitor.py): the field walker and the status screen as
plain functions, then both commands as subprocesses against a live arbiter."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time

import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import String

from skipvla_ros import monitor, rosenv, topics
from skipvla_ros.episodes import metrics_values

TASK = "put the red block in the box"
MODES = ("idle", "planner", "vla", "fault", "estop", "done")


# ---- format_message ----
def test_joint_state_field_by_field():
    msg = JointState(name=["joint1", "gripper"], position=[0.5, -1.25], velocity=[0.0, 0.0])
    msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id = 12, 500, "base_link"
    assert monitor.format_message(msg) == (
        "header:\n"
        "  stamp:\n"
        "    sec: 12\n"
        "    nanosec: 500\n"
        "  frame_id: base_link\n"
        "name:\n"
        "- joint1\n"
        "- gripper\n"
        "position:\n"
        "- 0.5\n"
        "- -1.25\n"
        "velocity:\n"
        "- 0.0\n"
        "- 0.0\n"
        "effort: []")


def test_diagnostic_array_nests_statuses_and_key_values():
    msg = DiagnosticArray(status=[
        DiagnosticStatus(level=DiagnosticStatus.ERROR, name="skipvla: episode", message="running",
                         hardware_id="arbiter", values=[KeyValue(key="task", value=TASK),
                                                        KeyValue(key="planner_share", value="0.500")]),
        DiagnosticStatus(name="other")])
    msg.header.stamp.sec = 3
    assert monitor.format_message(msg) == (
        "header:\n"
        "  stamp:\n"
        "    sec: 3\n"
        "    nanosec: 0\n"
        "  frame_id: ''\n"
        "status:\n"
        "- level: 2\n"
        "  name: 'skipvla: episode'\n"
        "  message: running\n"
        "  hardware_id: arbiter\n"
        "  values:\n"
        f"  - key: task\n"
        f"    value: {TASK}\n"
        "  - key: planner_share\n"
        "    value: '0.500'\n"
        "- level: 0\n"
        "  name: other\n"
        "  message: ''\n"
        "  hardware_id: ''\n"
        "  values: []")


def test_large_numeric_arrays_are_summarised_unless_full():
    msg = Image(height=480, width=640, encoding="rgb8", step=640 * 3, data=bytes(640 * 480 * 3))
    text = monitor.format_message(msg)
    assert text.endswith("encoding: rgb8\nis_bigendian: 0\nstep: 1920\ndata: <921600 values>")
    assert len(text.splitlines()) == 11
    small = Image(height=1, width=2, encoding="mono8", step=2, data=bytes([7, 255]))
    assert monitor.format_message(small).endswith("data:\n- 7\n- 255")
    long = JointState(position=[float(i) for i in range(33)])
    assert "position: <33 values>" in monitor.format_message(long)
    full = monitor.format_message(long, full=True)
    assert "- 32.0" in full and "<33 values>" not in full


def test_strings_are_quoted_where_yaml_would_misread_them():
    for value, shown in (("idle", "idle"), ("", "''"), ("1.0", "'1.0'"), ("true", "'true'"), ("a: b", "'a: b'"),
                         ("it's", "it's"), ("two\nlines", '"two\\nlines"'), (".inf", "'.inf'"), (".NaN", "'.NaN'"),
                         ("2026-12-23", "'2026-12-23'"), ("2026-13-45", "'2026-13-45'"), ("0x1F", "'0x1F'"), ("1_000", "'1_000'")):
        assert monitor.format_message(String(data=value)) == f"data: {shown}"


# ---- format_status and the QoS choice ----
def test_status_screen_shows_the_arbiter_metrics():
    values = {"episode": "2", "task": TASK, "mode": "vla", "result": "running", "reason": "",
              "wall_time_s": "12.300", "time_planner_s": "4.000", "time_vla_s": "8.300", "time_fault_s": "0.000",
              "vla_queries": "7", "vla_chunk_queries": "5", "vla_features_queries": "2", "planner_calls": "3",
              "planner_fallbacks": "1", "planner_share": "0.325", "switches": "4",
              "last_switch": "planner -> vla: arrived within eps_d", "faults": "0"}
    text = monitor.format_status("vla", 2.5, False, values, 0.3, domain_id=7, clock="12:00:00")
    assert text.splitlines() == [
        "skipvla status  ROS_DOMAIN_ID=7  12:00:00",
        "mode           vla  for 2.5 s",
        f"episode        2: {TASK}",
        "result         running",
        "wall time      12.3 s   (planner 4.0 s, vla 8.3 s, fault 0.0 s)",
        "VLA queries    7   (chunks 5, features-only 2)",
        "planner        3 calls, 1 fell back to the VLA",
        "planner share  0.33",
        "last switch    planner -> vla  (arrived within eps_d)   [4 planner<->vla switches]",
        "metrics age    0.3 s",
    ]
    idle = monitor.format_status("idle", 4.0, True, None, None)
    assert "idle  for >= 4.0 s" in idle and "no /skipvla/metrics yet" in idle


def test_subscription_qos_matches_the_publishers():
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    latched, events, sensor = topics.qos("latched"), topics.qos("events"), topics.qos("sensor")
    q = monitor.compatible_qos([latched])
    assert (q.durability, q.reliability) == (DurabilityPolicy.TRANSIENT_LOCAL, ReliabilityPolicy.RELIABLE)
    q = monitor.compatible_qos([latched, events])
    assert (q.durability, q.reliability) == (DurabilityPolicy.VOLATILE, ReliabilityPolicy.RELIABLE)
    q = monitor.compatible_qos([events, sensor])
    assert (q.durability, q.reliability) == (DurabilityPolicy.VOLATILE, ReliabilityPolicy.BEST_EFFORT)
    q = monitor.compatible_qos([])
    assert (q.durability, q.reliability) == (DurabilityPolicy.VOLATILE, ReliabilityPolicy.BEST_EFFORT)


def test_message_class_from_a_type_name():
    assert monitor.message_class("diagnostic_msgs/msg/DiagnosticArray") is DiagnosticArray
    assert monitor.message_class("std_msgs/String") is String
    with pytest.raises(ValueError, match="not found"):
        monitor.message_class("std_msgs/msg/NoSuchType")


# ---- the commands against a live graph ----
CLI = [sys.executable, "-m", "skipvla_ros.cli"]


def start(env, *args) -> subprocess.Popen:
    return subprocess.Popen([*CLI, *args], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finish(proc: subprocess.Popen, timeout: float = 60.0) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"{proc.args} did not end within {timeout:.0f} s; stdout {out!r}, stderr {err[-2000:]!r}")
    return proc.returncode, out, err


def mode_line(text: str) -> str:
    return next(line for line in text.splitlines() if line.startswith("mode "))


def test_echo_and_status_of_an_idle_arbiter(graph):
    graph.start("arbiter")
    env = rosenv.ros_environment(graph.domain_id)
    procs = [start(env, "echo", "/skipvla/mode", "--once", "--timeout", "30"),
             start(env, "echo", "skipvla/mode", "--type", "std_msgs/msg/String", "--once", "--timeout", "30"),
             start(env, "status", "--once", "--timeout", "8"),
             start(env, "echo", "/skipvla/mode", "--type", "std_msgs/Bool", "--once", "--timeout", "30")]
    (rc1, echo1, err1), (rc2, echo2, err2), (rc3, status, err3), (rc4, _, err4) = [finish(p) for p in procs]
    assert (rc1, echo1) == (0, "data: idle\n---\n"), err1
    assert (rc2, echo2) == (0, "data: idle\n---\n"), err2
    assert rc4 == 2 and "is std_msgs/msg/String in the graph, not --type std_msgs/Bool" in err4, err4
    assert rc3 == 0, err3
    assert f"ROS_DOMAIN_ID={graph.domain_id}" in status
    assert mode_line(status).split()[1] == "idle"
    assert "no /skipvla/metrics yet" in status


def test_status_and_echo_follow_an_episode(graph):
    # No planner or VLA node runs here: the task waits start_wait_s for readers of their requests, then starts.
    graph.start("arbiter", params={"timeout_s": 120.0, "start_wait_s": 0.5})
    env = rosenv.ros_environment(graph.domain_id)
    # The live screen, piped: a snapshot each time something new came, until Ctrl-C.
    live = start(env, "status")
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(live.stdout), daemon=True)
    reader.start()
    with graph.client("test_monitor") as ros:
        metrics = ros.subscribe(topics.METRICS, DiagnosticArray, qos="events")
        task_pub = ros.publisher(topics.TASK, String, qos="latched")
        ros.wait_for_subscribers(task_pub, timeout=20)
        task_pub.publish(String(data=TASK))
        values = metrics_values(metrics.wait(lambda m: metrics_values(m) is not None, timeout=20))
        assert values["task"] == TASK
        procs = [start(env, "status", "--once", "--timeout", "30"),
                 start(env, "echo", "/skipvla/metrics", "--count", "2", "--timeout", "30")]
        (rc, status, err), (rc2, echo, err2) = [finish(p) for p in procs]
    assert rc == 0, err
    assert f"episode        1: {TASK}" in status
    assert mode_line(status).split()[1] in MODES
    for label in ("result", "wall time", "VLA queries", "planner ", "planner share", "last switch"):
        assert any(line.startswith(label) for line in status.splitlines()), (label, status)
    assert rc2 == 0, err2
    assert echo.count("\n---\n") == 2 and echo.endswith("---\n")
    assert "  name: 'skipvla: episode'" in echo and f"    value: {TASK}" in echo
    deadline = time.monotonic() + 30
    while not any(TASK in line for line in lines) and time.monotonic() < deadline:
        time.sleep(0.2)
    live.send_signal(signal.SIGINT)
    try:
        rc3 = live.wait(timeout=20)
    except subprocess.TimeoutExpired:
        live.kill()
        pytest.fail("skipvla status did not end on SIGINT")
    reader.join(timeout=5)
    err3 = live.stderr.read()
    text = "".join(lines)
    assert rc3 == 0, err3
    assert "\x1b[" not in text  # no screen clearing when piped
    assert "mode " in text and f"1: {TASK}" in text, text[-2000:]


def test_nothing_in_the_domain_is_a_clear_failure():
    domain_id = rosenv.free_domain_id()
    try:
        env = rosenv.ros_environment(domain_id)
        procs = [start(env, "status", "--once", "--timeout", "2"),
                 start(env, "echo", "/skipvla/nothing_here", "--once", "--timeout", "2"),
                 start(env, "echo", "/skipvla/typed", "--type", "std_msgs/String", "--once", "--timeout", "2")]
        (rc, out, err), (rc2, out2, err2), (rc3, out3, err3) = [finish(p) for p in procs]
    finally:
        rosenv.release_domain_id(domain_id)
    assert (rc, out) == (1, "")
    assert "nothing on /skipvla/mode or /skipvla/metrics" in err and f"ROS_DOMAIN_ID={domain_id}" in err
    assert (rc2, out2) == (1, "")
    assert "topic /skipvla/nothing_here not found" in err2
    assert (rc3, out3) == (1, "")
    assert "0 of 1 message(s) on /skipvla/typed" in err3 and "no publisher" in err3
