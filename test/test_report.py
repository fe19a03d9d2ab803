"""``skipvla report``: the paper's table, the speedup over vla_only and the CDF plot from recorder summaries."""

import json

import pytest

from skipvla_ros import cli, recording


def summary(folder, task, indicator, result, wall, queries=8):
    metrics = {"episode": "1", "task": task, "indicator": indicator, "result": result, "wall_time_s": str(wall),
               "vla_queries": str(queries), "planner_share": "0.3" if indicator != "vla_only" else "0.000"}
    folder.mkdir()
    recording.write_json(folder / "summary.json", {"task": task, "result": result, "metrics": metrics,
                                                   "modes": [{"t_s": 0.0, "mode": "planner"}]})


@pytest.fixture
def episodes(tmp_path):
    red = "put the red block in the box"
    for k, (indicator, result, wall) in enumerate([("skipvla", "success", 10.0), ("skipvla", "success", 12.0),
                                                   ("skipvla", "timeout", 90.0), ("vla_only", "success", 20.0),
                                                   ("vla_only", "success", 22.0)]):
        summary(tmp_path / f"ep{k + 1:04d}_x", red, indicator, result, wall)
    summary(tmp_path / "ep0006_x", "put the cup on the plate", "skipvla", "success", 7.0)
    (tmp_path / "ep0007_x").mkdir()         # killed mid-episode: no final result yet
    recording.write_json(tmp_path / "ep0007_x" / "summary.json", {"task": red, "result": "running", "metrics": {}})
    (tmp_path / "ep0008_x").mkdir()         # a summary cut short (a full disk)
    (tmp_path / "ep0008_x" / "summary.json").write_text('{"task": "put the red')
    return tmp_path


def test_report_tabulates_per_task_and_mode_with_the_speedup(episodes, tmp_path_factory, capsys):
    out = tmp_path_factory.mktemp("report")
    assert cli.main(["report", str(episodes), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    result = json.loads(printed.strip().splitlines()[-1])
    single = result["rows"]["single"]
    assert single["skipvla"]["sr"] == pytest.approx(2 / 3, abs=1e-3) and single["skipvla"]["wall_s_median"] == 11.0
    assert single["vla_only"]["sr"] == 1.0 and single["vla_only"]["wall_s_median"] == 21.0
    assert result["speedup"] == {"single": {"skipvla": pytest.approx(21 / 11, abs=1e-3)}}
    assert result["rows"]["put the cup on the plate"]["skipvla"]["n"] == 1      # a task of the lab's own
    assert result["left_out"] == 2 and "left out (no final result): ep0007_x, ep0008_x" in printed
    assert "single: speedup over vla_only (median wall time) skipvla 1.91x" in printed
    assert (out / "cdf.png").stat().st_size > 1000


def test_no_finished_episode_says_so(tmp_path, capsys):
    assert cli.main(["report", str(tmp_path)]) == 1
    assert "no finished episode" in capsys.readouterr().out
