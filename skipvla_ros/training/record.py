"""``skipvla record --task TASK --episodes N --out DIR``: demonstrations of the scripted sim expert
(a STAND-IN for a human demonstrator) on the PyBullet YAM stand-in, in-process (no ROS), written as a
LeRobotDataset of the schema in :mod:`skipvla_ros.training.dataset`.

The layout seeds run on from ``seed``, one per episode, through the tasks in turn (``single``: the block colour
drawn from it too, unless ``--colour``): no two episodes share a layout, so a held-out episode of one task is
no training episode's scene of another (seeds restarting per task gave them the same layouts and targets). An
episode the expert fails is not saved and the next seed is tried (reported).
The expert runs at the control rate (30 Hz); every ``frame_stride``-th control step is a frame
(``fps = control_rate / frame_stride``), its action the target of the last step before the next frame.
Cameras as sim_arm publishes them: the workspace RGB-D camera with config/sim.yaml's extrinsics and
field of view, and the wrist camera.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from skipvla_ros.training import dataset as schema

CONTROL_RATE_HZ = 30.0
TIMEOUT_S = {"single": 40.0, "multi": 70.0, "stack": 70.0}


def episode_colour(task: str, seed: int, colour: str) -> str:
    """The block colour of an episode: ``colour`` unless it is ``random`` (then drawn from the seed)."""
    from skipvla_ros.standins.yam_sim import COLOURS

    if colour != "random":
        return colour
    return list(COLOURS)[int(np.random.default_rng([seed, 7]).integers(len(COLOURS)))] if task == "single" else "red"


class _EpisodeFrames:
    """``run_episode``'s ``on_action``: a frame (cameras, state) every ``stride`` control steps, its action
    the target of the last step before the next frame."""

    def __init__(self, sim, ds, task_text: str, stride: int, workspace_size, wrist_size):
        self.sim, self.ds, self.text, self.stride = sim, ds, task_text, stride
        self.workspace_size, self.wrist_size = workspace_size, wrist_size
        self.names = schema.Schema()
        self.step, self.pending, self.last = 0, None, None

    def __call__(self, action) -> None:
        n = self.names
        if self.step % self.stride == 0:
            rgb, depth = self.sim.render_workspace(*self.workspace_size)
            self.pending = {n.workspace: rgb, n.wrist: self.sim.render_wrist(*self.wrist_size),
                            n.depth: schema.encode_depth(depth),
                            n.state: self.sim.joint_positions().astype(np.float32), "task": self.text}
        self.last = np.asarray(action, np.float32)
        self.step += 1
        if self.step % self.stride == 0:
            self.flush()

    def flush(self) -> None:
        """Add the frame waiting for its action (the episode ended within a stride: the last action)."""
        if self.pending is not None:
            self.ds.add_frame({**self.pending, self.names.action: self.last})
            self.pending = None


def record(tasks: list[str], episodes: int, out: str | Path, seed: int = 0, colour: str = "random",
           frame_stride: int = 1, workspace_size=(320, 240), wrist_size=(160, 120), speed: float = 1.0,
           overwrite: bool = False, progress: bool = True) -> dict:
    """Record ``episodes`` successful episodes of each task into ``out``; returns a summary dict."""
    from lerobot.utils.utils import SuppressProgressBars
    from tqdm import tqdm

    from skipvla_ros.bench.detector import sim_camera
    from skipvla_ros.standins.expert import ScriptedExpert, run_episode
    from skipvla_ros.standins.yam_sim import TASKS, YamSim

    for task in tasks:
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}; one of {TASKS}")
    if episodes < 1 or frame_stride < 1:
        raise ValueError("episodes and frame_stride must be >= 1")
    fps = CONTROL_RATE_HZ / frame_stride
    if abs(fps - round(fps)) > 1e-9:
        raise ValueError(f"frame_stride {frame_stride} does not divide the {CONTROL_RATE_HZ:g} Hz control rate")
    out = Path(out).expanduser().resolve()
    (ww, wh), (rw, rh) = workspace_size, wrist_size
    ds = schema.create(out, fps, (wh, ww), (rh, rw), overwrite=overwrite)
    sim = YamSim(tasks[0], seed=seed, camera_config=sim_camera())
    fx, fy, cx, cy = sim.intrinsics(ww, wh)
    wfx, wfy, wcx, wcy = sim.intrinsics(rw, rh, wrist=True)
    schema.write_sidecar(
        out, {"width": ww, "height": wh, "fx": fx, "fy": fy, "cx": cx, "cy": cy,
              "T_base_camera_optical": sim.workspace_extrinsics()},
        {"width": rw, "height": rh, "fx": wfx, "fy": wfy, "cx": wcx, "cy": wcy},
        source="scripted sim expert (STAND-IN demonstrator) on the PyBullet YAM stand-in",
        control_rate_hz=CONTROL_RATE_HZ, frame_stride=frame_stride, expert_speed=speed)

    summary = {"dataset": str(out), "fps": int(round(fps)), "episodes": 0, "frames": 0, "failed_seeds": {},
               "tasks": {}}
    t0 = time.perf_counter()
    bar = tqdm(total=episodes * len(tasks), desc="record", unit="episode", disable=not progress)
    try:
        s = seed
        for task in tasks:
            done, first = 0, s
            summary["failed_seeds"][task] = []
            while done < episodes:
                if s - first >= 2 * episodes + 5:
                    raise RuntimeError(f"{task}: the expert failed on {len(summary['failed_seeds'][task])} seeds")
                col = episode_colour(task, s, colour)
                sim.task, sim.colour = task, col
                sim.reset(s)
                expert = ScriptedExpert(task, colour=col, control_rate_hz=CONTROL_RATE_HZ, speed=speed)
                frames = _EpisodeFrames(sim, ds, sim.task_text(), frame_stride, (ww, wh), (rw, rh))
                try:
                    result = run_episode(sim, expert, timeout_s=TIMEOUT_S[task], on_action=frames,
                                         stop_at_success=False)
                finally:
                    expert.close()
                frames.flush()
                if result["success"] and ds.episode_buffer and ds.episode_buffer["size"] > 0:
                    n = ds.episode_buffer["size"]
                    with SuppressProgressBars():       # the datasets library's bar per episode
                        ds.save_episode()
                    done += 1
                    summary["episodes"] += 1
                    summary["frames"] += n
                    summary["tasks"].setdefault(task, {"episodes": 0, "seeds": []})
                    summary["tasks"][task]["episodes"] += 1
                    summary["tasks"][task]["seeds"].append(s)
                    bar.update(1)
                    bar.set_postfix(frames=summary["frames"])
                else:
                    summary["failed_seeds"][task].append(s)
                    bar.write(f"[record] {task} seed {s}: the expert (stand-in) failed; not saved")
                    if ds.episode_buffer and ds.episode_buffer["size"] > 0:
                        ds.clear_episode_buffer()
                s += 1
    finally:
        bar.close()
        ds.stop_image_writer()
        ds.finalize()
        sim.close()
    summary["wall_s"] = round(time.perf_counter() - t0, 1)
    return summary


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", required=True,
                        help="single | multi | stack, or several comma-separated (episodes of each)")
    parser.add_argument("--episodes", type=int, required=True, help="successful episodes per task")
    parser.add_argument("--out", required=True, help="dataset folder to create (a LeRobotDataset)")
    parser.add_argument("--seed", type=int, default=0, help="layout seed of the first episode (then +1 each)")
    parser.add_argument("--colour", default="random", help="block of `single`: red, green, blue or random")
    parser.add_argument("--frame-stride", type=int, default=1,
                        help="a frame every N control steps (30 Hz / N frames per second; 3: 10 fps)")
    parser.add_argument("--workspace-size", default="320x240", help="workspace camera WIDTHxHEIGHT")
    parser.add_argument("--wrist-size", default="160x120", help="wrist camera WIDTHxHEIGHT")
    parser.add_argument("--speed", type=float, default=1.0, help="expert speed (1: about 8 s per pick-and-place)")
    parser.add_argument("--overwrite", action="store_true", help="replace --out if it exists")


def _size(text: str) -> tuple[int, int]:
    width, _, height = text.lower().partition("x")
    return int(width), int(height)


def run_cli(args) -> int:
    summary = record([t for t in args.task.split(",") if t], args.episodes, args.out, seed=args.seed,
                     colour=args.colour, frame_stride=args.frame_stride, workspace_size=_size(args.workspace_size),
                     wrist_size=_size(args.wrist_size), speed=args.speed, overwrite=args.overwrite)
    for task, info in summary["tasks"].items():
        failed = summary["failed_seeds"][task]
        print(f"{task}: {info['episodes']} episodes (seeds {info['seeds'][0]}..{info['seeds'][-1]}"
              f"{', expert failed on ' + str(failed) if failed else ''})")
    print(f"{summary['dataset']}: {summary['episodes']} episodes, {summary['frames']} frames at {summary['fps']} fps"
          f" ({summary['wall_s']} s); scripted sim expert (stand-in)")
    return 0
