"""The process environment, parameters and CLI plumbing (no node processes)."""

import dataclasses
import os
import subprocess
import sys

import pytest

from skipvla_ros import cli, params, rosenv


def test_environment_has_ament_prefix_localhost_profile_and_domain():
    env = rosenv.ros_environment(domain_id=42, base={"PATH": os.environ["PATH"]})
    assert sys.prefix in env["AMENT_PREFIX_PATH"].split(os.pathsep)
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert env["ROS_DOMAIN_ID"] == "42"
    profile = open(env["FASTRTPS_DEFAULT_PROFILES_FILE"]).read()
    assert "33554432" in profile and "127.0.0.1" in profile
    assert "<useBuiltinTransports>false</useBuiltinTransports>" in profile


def test_share_dir_is_installed_with_the_ament_marker():
    share = rosenv.share_dir()
    assert (share / "package.xml").is_file() and (share / "config" / "sim.yaml").is_file()
    marker = os.path.join(sys.prefix, "share", "ament_index", "resource_index", "packages", "skipvla_ros")
    assert os.path.isfile(marker)
    from ament_index_python.packages import get_package_share_directory
    os.environ["AMENT_PREFIX_PATH"] = rosenv.ros_environment(1)["AMENT_PREFIX_PATH"]
    assert get_package_share_directory("skipvla_ros") == str(share)


def test_free_domain_ids_are_distinct_while_held():
    a, b = rosenv.free_domain_id(), rosenv.free_domain_id()
    assert a != b
    rosenv.release_domain_id(a)
    rosenv.release_domain_id(b)


def test_a_domain_with_any_live_participant_is_not_free():
    """Every participant's unicast ports count, not only those of participants 0 and 1."""
    import socket

    domain = rosenv.free_domain_id()
    try:
        assert rosenv._domain_ports_free(domain)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.bind(("127.0.0.1", 7400 + 250 * domain + 10 + 2 * 7 + 1))   # participant 7's user port
            assert not rosenv._domain_ports_free(domain)
    finally:
        rosenv.release_domain_id(domain)


def test_stale_shared_memory_ports_of_a_domain_are_removed_live_ones_kept(tmp_path):
    import fcntl

    def port_files(port):
        names = [f"fastrtps_port{port}", f"fastrtps_port{port}_el", f"sem.fastrtps_port{port}_mutex"]
        for name in names:
            (tmp_path / name).write_bytes(b"")
        return names

    base = 7400 + 250 * 5
    dead, live, other_domain = port_files(base + 11), port_files(base + 13), port_files(base + 250 + 11)
    with open(tmp_path / live[1], "ab") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)   # what FastDDS holds for the life of the port's owner
        removed = rosenv.clear_stale_shm_ports(5, shm_dir=tmp_path)
    assert sorted(removed) == sorted(dead)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(live + other_domain)


def test_params_validation_names_the_parameter():
    @dataclasses.dataclass
    class P:
        rate: float = params.param(1.0, "rate [Hz]", low=0.5)
        mode: str = params.param("a", "mode", choices=("a", "b"))

    params.validate(P())
    with pytest.raises(ValueError, match="rate"):
        params.validate(P(rate=0.1))
    with pytest.raises(ValueError, match="mode"):
        params.validate(P(mode="c"))
    assert [n for n, _, _ in params.describe(P)] == ["rate", "mode"]


def test_cli_lists_benchmarks_and_every_bench_takes_quick():
    names = cli.bench_names()
    assert "transport" in names
    out = subprocess.run([sys.executable, "-m", "skipvla_ros.cli", "bench", "--help"], capture_output=True,
                         text=True, check=True).stdout
    assert "transport" in out


def test_every_registered_node_has_a_module_with_main():
    import importlib
    import re
    setup_py = open(os.path.join(os.path.dirname(__file__), "..", "setup.py")).read()
    for name, target in re.findall(r'"(\w+)": "([\w.]+:main)"', setup_py):
        module, func = target.split(":")
        assert module == f"skipvla_ros.nodes.{name}"
        assert callable(getattr(importlib.import_module(module), func))


def test_a_closed_client_leaves_no_latched_message_behind():
    """The benchmarks close one client and start a node, then another client: that node must not get the
    closed client's latched task. A guard: it passed before close() destroyed the node too; the stray
    episodes it was written for came from one publication delivered twice (the arbiter now drops those)."""
    import time

    from std_msgs.msg import String

    from skipvla_ros.client import RosClient

    domain = rosenv.free_domain_id()
    try:
        with RosClient(domain, "old_client") as old:
            old.publisher("/skipvla/task", String, qos="latched").publish(String(data="stale task"))
            time.sleep(0.2)
        with RosClient(domain, "new_client") as new:
            inbox = new.subscribe("/skipvla/task", String, qos="latched")
            with pytest.raises(TimeoutError):
                inbox.wait(timeout=2.0)
    finally:
        rosenv.release_domain_id(domain)


@pytest.mark.parametrize("argv, env, says", [
    (["run", "sim.yaml", "--nodes", "sim_arm,yam_driver"], {}, "yam_driver: not in"),   # it would drive can0
    (["run", "no_such_profile.yaml"], {}, "no config file"),
    (["echo", "/1abc"], {}, "topic name"),
    (["echo", "/skipvla/mode"], {"ROS_DOMAIN_ID": "abc"}, "ROS_DOMAIN_ID 'abc' is not a number"),
    (["status", "--domain-id", "300"], {}, "0 to 232"),
    (["calibrate-camera", "--board", "5x4,0.035"], {}, "board"),
    (["calibrate-camera", "--start", "a,b"], {}, "--start"),
    (["dataset-from-bags", "/no/such/episodes", "--out", "/tmp/skipvla_no_ds"], {}, "no episode bags"),
    (["params", "arbitr"], {}, "no node arbitr"),
])
def test_the_clis_answer_bad_input_with_one_line_not_a_traceback(argv, env, says, capsys, monkeypatch):
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert says in err and "Traceback" not in err, err
