"""Topic level, the whole graph: sim_arm, camera_bridge, box_detector, vla (scripted stand-in, tiny SmolVLA
tokens), planner and arbiter complete `single`, observed on the wire; and with the planner made to fail, the
episode still completes in VLA mode (the fallback).

The scorer is untrained (``vla_fixtures.graph_assets``): this tests the graph and the indicator, not which box
the scorer picks (``skipvla bench scorer`` measures that)."""

from __future__ import annotations

import itertools

import pytest
from std_msgs.msg import Bool
from trajectory_msgs.msg import JointTrajectory

from skipvla_ros import experiment, topics
from skipvla_ros.episodes import EpisodeRunner, task_readers


def start_graph(graph, assets, **overrides):
    for node, params in experiment.graph_overrides(assets, "single", 0.25, seed=300).items():
        graph.overrides[node] = {**params, **overrides.get(node, {})}
    graph.start_all([n for n in experiment.NODES if n != "arbiter"], timeout=180.0)
    experiment.wait_ready(graph)
    graph.start("arbiter", params={"mode": "skipvla"})


def without_faults(modes: list[str]) -> list[str]:
    """The mode sequence with watchdog faults (a stale joint state on a loaded machine) taken out."""
    return [m for m, _ in itertools.groupby(m for m in modes if m != "fault")]


def test_full_graph_completes_single_planner_vla_planner_vla_done(graph, graph_assets):  # noqa: F811
    start_graph(graph, graph_assets)
    with graph.client("test_e2e") as ros:
        trajectories = ros.subscribe(topics.ARM_COMMAND, JointTrajectory)
        plans = ros.subscribe(topics.PLANNER_TRAJECTORY, JointTrajectory, qos="events")
        chunks = ros.subscribe(topics.VLA_ACTION_CHUNK, JointTrajectory, qos="events")
        success = ros.subscribe(topics.SIM_TASK_SUCCESS, Bool, qos="latched")
        record = EpisodeRunner(ros, task_readers(graph)).run(experiment.TASKS["single"], timeout_s=150.0)
        assert record.success, (record.result, record.metrics, graph.logs())
        # planner -> vla -> planner -> vla -> done. The untrained scorer's pick can be a wrong box: the VLA
        # stand-in then goes on to the right one, and a dropped or missed block adds a grasp-and-place cycle.
        modes = without_faults(record.modes)
        assert modes[:4] == ["planner", "vla", "planner", "vla"] and modes[-2:] == ["vla", "done"], record.modes
        assert modes[:-1] == ["planner", "vla"] * (len(modes) // 2), record.modes
        assert plans.count >= 1 and chunks.count >= 1
        forwarded = {len(m.points) for m in trajectories.messages}
        assert any(n > 25 for n in forwarded), "a planner trajectory reached the arm controller"
        assert 25 in forwarded, "a VLA chunk's n_action_steps reached the arm controller"
        assert success.wait(lambda m: m.data, timeout=5)
        assert int(record.metrics["vla_features_queries"]) >= 1
        assert float(record.metrics["planner_share"]) > 0.1
    # SIGINT stops every node cleanly: exit 0, no traceback. A guard: the race it guards against (a thread
    # publishing, or the executor waiting, as the context shuts down: RCLError in sim_arm's cameras and the
    # arbiter's spin) showed in most benchmark logs but did not in this test on the code before the fix.
    codes = graph.stop_all()
    assert set(codes.values()) == {0}, (codes, graph.logs())
    assert "Traceback" not in graph.logs(tail=10**7), graph.logs()


def test_with_the_planner_failing_the_vla_takes_every_transit(graph, graph_assets):  # noqa: F811
    # A hover half a metre above the target is out of the arm's top-down reach: every plan fails (IK).
    start_graph(graph, graph_assets, planner={"clearance": 0.5})
    with graph.client("test_e2e_fallback") as ros:
        record = EpisodeRunner(ros, task_readers(graph)).run(experiment.TASKS["single"], timeout_s=150.0)
    assert record.success, (record.result, record.metrics)
    assert int(record.metrics["planner_fallbacks"]) >= 1
    assert "vla" in record.modes and float(record.metrics["time_vla_s"]) > 0


def test_experiment_modes_name_the_arbiter_parameters():
    assert experiment.arbiter_params("vla_only") == {"mode": "vla_only"}
    assert experiment.arbiter_params("skipvla+hiding") == {"mode": "skipvla", "latency_hiding": True}
    assert experiment.arbiter_params("height-hiding") == {"mode": "height", "latency_hiding": False}
    for bad in ("fast", "skipvla+fast", "+hiding"):
        with pytest.raises(ValueError, match="unknown mode"):
            experiment.arbiter_params(bad)


def test_bench_e2e_takes_one_scorer_or_one_per_task():
    from pathlib import Path

    from skipvla_ros.bench.e2e import scorers_by_task

    assert scorers_by_task("/s", {"single", "multi"}) == {"single": Path("/s"), "multi": Path("/s")}
    assert scorers_by_task("single=/a,multi=/b,stack=/c", {"single", "multi"})["multi"] == Path("/b")
    with pytest.raises(ValueError, match="stack"):
        scorers_by_task("single=/a", {"single", "stack"})


class FakeGraph:
    """What run_modes uses of a Graph, with the arbiter's parameters at each start written down."""

    def __init__(self, tmp_path):
        self.overrides = {"arbiter": {"timeout_s": 90.0}}
        self.started: list[dict] = []
        self.exited: dict[str, int] = {}
        self.log_dir = tmp_path
        (tmp_path / "vla.log").write_text("loading the policy\nSegmentation fault\n")
        self.nodes = {"vla": type("Node", (), {"log_path": tmp_path / "vla.log"})()}
        self.calls: list[str] = []
        self.arbiter_fails = False

    def stop(self, name):
        self.calls.append(f"stop {name}")

    def start(self, name):
        self.calls.append(f"start {name}")
        if name == "arbiter":
            if self.arbiter_fails:
                raise RuntimeError("arbiter exited with code 1 while starting")
            self.started.append(dict(self.overrides["arbiter"]))

    def crashed(self):
        return dict(self.exited)

    def client(self, name):
        import contextlib

        return contextlib.nullcontext(None)


class FakeRunner:
    """An EpisodeRunner whose episodes succeed at once; the second one sees the vla node exit."""

    runs = 0

    def __init__(self, ros, readers, check=None):
        self.check = check
        self.graph = FakeRunner.graph

    def run(self, task, timeout_s):
        from skipvla_ros.episodes import EpisodeRecord

        FakeRunner.runs += 1
        if FakeRunner.runs == FakeRunner.dies_at:
            self.graph.exited["vla"] = -11
            self.check()
        return EpisodeRecord(True, "success", {"wall_time_s": "8.0", "vla_queries": "9"})


@pytest.fixture
def fake_graph(tmp_path, monkeypatch):
    graph = FakeGraph(tmp_path)
    FakeRunner.graph, FakeRunner.runs, FakeRunner.dies_at = graph, 0, None
    monkeypatch.setattr(experiment, "EpisodeRunner", FakeRunner)
    monkeypatch.setattr(experiment, "task_readers", lambda graph: [])
    return graph


def test_run_modes_checks_every_mode_before_the_first_episode(fake_graph):
    with pytest.raises(ValueError, match="vla-only"):
        experiment.run_modes(fake_graph, "single", ["skipvla", "vla-only"], 2, 0.25, log=lambda _: None)
    assert fake_graph.calls == []


def test_run_modes_gives_each_mode_its_own_arbiter_parameters_alone(fake_graph):
    rows = experiment.run_modes(fake_graph, "single", ["skipvla-hiding", "skipvla"], 2, 0.25, log=lambda _: None)
    assert [r.mode for r in rows] == ["skipvla-hiding", "skipvla"] and all(len(r.records) == 2 for r in rows)
    assert fake_graph.started == [{"timeout_s": 90.0, "mode": "skipvla", "latency_hiding": False},
                                  {"timeout_s": 90.0, "mode": "skipvla"}]   # hiding back to the arbiter's default


def test_run_modes_ends_with_what_it_measured_when_a_node_exits(fake_graph):
    FakeRunner.dies_at = 5   # the second episode of the second mode
    with pytest.raises(experiment.ExperimentAborted) as aborted:
        experiment.run_modes(fake_graph, "single", ["skipvla", "vla_only", "height"], 3, 0.25, log=lambda _: None)
    message = str(aborted.value)
    assert message.startswith("single vla_only latency 0.25 s, episode 2/3: node(s) exited: {'vla': -11}")
    assert "Segmentation fault" in message   # the end of the dead node's log
    assert [(r.mode, len(r.records)) for r in aborted.value.rows] == [("skipvla", 3), ("vla_only", 1)]


def test_an_episode_wait_ends_when_the_check_raises():
    """The check runs while the episode's metrics are awaited, not only at its timeout."""
    import time
    from types import SimpleNamespace

    from skipvla_ros.episodes import EpisodeRunner

    class Inbox:
        messages = []

        def last(self):
            return None

        def clear(self):
            pass

        def wait(self, timeout, new):
            time.sleep(min(timeout, 0.2))
            raise TimeoutError("nothing")

    ros = SimpleNamespace(subscribe=lambda *a, **k: Inbox(), publisher=lambda *a, **k: SimpleNamespace(
        publish=lambda msg: None), call=lambda *a: SimpleNamespace(message="layout"),
        wait_for_subscribers=lambda *a, **k: None)
    calls = []

    def check():
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("node(s) exited: {'arbiter': 1}")

    runner = EpisodeRunner(ros, check=check)
    tic = time.monotonic()
    with pytest.raises(RuntimeError, match="arbiter"):
        runner.run("a task", timeout_s=60.0)
    assert time.monotonic() - tic < 5.0


def test_an_abort_before_the_first_episode_leaves_no_rows_and_no_plot(fake_graph, tmp_path):
    fake_graph.arbiter_fails = True
    with pytest.raises(experiment.ExperimentAborted, match="while starting") as aborted:
        experiment.run_modes(fake_graph, "single", ["skipvla", "vla_only"], 2, 0.25, log=lambda _: None)
    assert aborted.value.rows == []
    assert experiment.cdf_plot(aborted.value.rows, tmp_path / "cdf.png", "t") is None
    assert experiment.table([]).count("\n") == 1     # the header alone
