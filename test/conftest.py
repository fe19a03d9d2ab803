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

import pytest

from skipvla_ros import rosenv
from skipvla_ros.runner import Graph

pytest_plugins = ("vla_fixtures",)   # the tiny SmolVLA and observations, see vla_fixtures

# This process's own participants (clients) use the project's environment too.
rosenv.apply_to_this_process()


@pytest.hookimpl(tryfirst=True, hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    setattr(item, f"rep_{report.when}", report)


def _graph(request, log_dir):
    g = Graph("sim.yaml", domain_id=rosenv.free_domain_id(), log_dir=log_dir)
    try:
        yield g
    finally:
        g.stop_all()
        reports = [getattr(request.node, f"rep_{w}", None) for w in ("setup", "call")]
        if any(r is not None and r.failed for r in reports) or getattr(request.session, "testsfailed", 0):
            print(g.logs())
        g.__exit__(None, None, None)


@pytest.fixture
def graph(request, tmp_path):
    """Node processes for one test, in a domain of their own."""
    yield from _graph(request, tmp_path / "logs")


@pytest.fixture(scope="module")
def module_graph(request, tmp_path_factory):
    """Node processes shared by the tests of one module (start once, e.g. a sim_arm several tests read)."""
    yield from _graph(request, tmp_path_factory.mktemp("logs"))
