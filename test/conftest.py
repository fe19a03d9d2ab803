"""Shared fixtures.

``graph``: start real node processes in a fresh ROS domain and tear them down (no orphans), e.g.

    def test_x(graph):
        graph.start("sim_arm", params={"camera_rate_hz": 0.0})    # waits until the node is up
        with graph.client() as ros:                              # an rclpy client in the same domain
            js = ros.subscribe("/joint_states", JointState)
            js.wait(timeout=5)

Nodes read ``config/sim.yaml`` (installed copy) plus the given overrides; their output goes to
``<tmp_path>/logs/<node>.log``, printed for a failing test.
"""

from __future__ import annotations

import contextlib

import pytest

from skipvla_ros import rosenv
from skipvla_ros.client import RosClient
from skipvla_ros.runner import Graph

# This process's own participants (clients) use the project's environment too.
rosenv.apply_to_this_process()


class NodeGraph(Graph):
    @contextlib.contextmanager
    def client(self, name: str = "test_client"):
        with RosClient(self.domain_id, name) as ros:
            yield ros

    def logs(self) -> str:
        if not self.log_dir or not self.log_dir.is_dir():
            return ""
        return "\n".join(f"----- {p.name} -----\n{p.read_text(errors='replace')[-4000:]}"
                         for p in sorted(self.log_dir.glob("*.log")))


@pytest.hookimpl(tryfirst=True, hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    setattr(item, f"rep_{report.when}", report)


@pytest.fixture
def graph(request, tmp_path):
    g = NodeGraph("sim.yaml", domain_id=rosenv.free_domain_id(), log_dir=tmp_path / "logs")
    try:
        yield g
    finally:
        g.stop_all()
        failed = any(getattr(request.node, f"rep_{w}", None) is not None and getattr(request.node, f"rep_{w}").failed
                     for w in ("setup", "call"))
        if failed:
            print(g.logs())
        g.__exit__(None, None, None)
