"""The scripted sim expert (stand-in) completes `single` driving `sim_arm` through the topics alone."""

from skipvla_ros.standins.expert_driver import ExpertDriver


def test_scripted_expert_completes_single_through_topics(graph):
    graph.start("sim_arm", params={"task": "single", "seed": 10, "camera_rate_hz": 0.0})
    with graph.client("test_expert") as ros:
        result = ExpertDriver(ros, task="single").run_episode(timeout_s=45.0)
    assert result.success, f"episode failed after {result.wall_s:.1f} s, {result.chunks} chunks ({result.reset_message})"
    assert result.wall_s < 30.0
