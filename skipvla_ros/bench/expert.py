"""``skipvla bench expert``: success rate of the scripted sim expert (a STAND-IN for a demonstrator and for
a VLA's skills) on the PyBullet YAM stand-in, driving ``sim_arm`` through the topics only.

Goal: >= 95 % of 50 seeds on ``single`` and ``multi``, >= 80 % on ``stack``. Last line:
``{"bench": "expert", "sr": {"single": ..., "multi": ..., "stack": ...}, "episodes": ..., ...}``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile

TASKS = ("single", "multi", "stack")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="skipvla bench expert", description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="5 episodes per task instead of 50")
    parser.add_argument("--episodes", type=int, default=None, help="episodes (seeds) per task")
    parser.add_argument("--tasks", default=",".join(TASKS))
    parser.add_argument("--timeout", type=float, default=None, help="per episode [s] (default by task)")
    args = parser.parse_args(argv)
    episodes = args.episodes or (5 if args.quick else 50)

    from skipvla_ros.runner import Graph
    from skipvla_ros.standins.expert_driver import ExpertDriver

    sr, wall, detail = {}, {}, {}
    log_dir = tempfile.mkdtemp(prefix="skipvla_bench_expert_")
    for task in args.tasks.split(","):
        timeout = args.timeout or {"single": 40.0, "multi": 70.0, "stack": 70.0}[task]
        with Graph("sim.yaml", log_dir=f"{log_dir}/{task}",
                   overrides={"sim_arm": {"task": task, "seed": 1000, "camera_rate_hz": 0.0}}) as graph:
            graph.start("sim_arm")
            with graph.client("bench_expert") as ros:
                driver = ExpertDriver(ros, task=task)
                results = []
                for i in range(episodes):
                    r = driver.run_episode(timeout_s=timeout)
                    results.append(r)
                    print(f"[expert stand-in] {task} {i + 1}/{episodes}: {'ok' if r.success else 'FAIL'}"
                          f" {r.wall_s:.1f} s ({r.reset_message})", file=sys.stderr, flush=True)
        ok = [r.wall_s for r in results if r.success]
        sr[task] = round(len(ok) / len(results), 3)
        wall[task] = round(statistics.median(ok), 2) if ok else None
        detail[task] = [r.reset_message for r in results if not r.success]
    print(json.dumps({"bench": "expert", "sr": sr, "episodes": episodes, "wall_s_median": wall,
                      "failed": detail, "note": "scripted expert and PyBullet arm are stand-ins"}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
