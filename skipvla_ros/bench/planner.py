"""``skipvla bench planner``: the motion planner core (``skipvla_ros.core.planning``) over seeded scenes of
the PyBullet YAM STAND-IN, without ROS.

Scenes: ``YamSim`` layouts (seed = scene index). Boxes (``--boxes``): ``truth`` (default), the ground
truth ``objects()`` as the detector reports them (axis-aligned bounds of each object in the base frame);
or ``detector``, the geometric detector core on the stand-in's 320x240 workspace frame with the arm at its
ready pose (as config/sim.yaml runs it), the target being the detected box nearest the target object (a
target the detector misses is reported, not planned). Even
scenes: the gripper open, the target a block (colour by seed). Odd scenes: the red block held in the
gripper (closed at the block's width; its box sits at the TCP, as a detector that still sees it would
report it), the target the open box. Start states: uniform random joint positions within the limits,
kept when the TCP is in the workspace in front of the arm (radius 0.12..0.5 m, |azimuth| <= 1.6 rad,
0.05..0.45 m above the table) and the state is collision-free in the planner's own scene.

Starts (``--starts``): ``random`` (the scenes above, default), or ``toggles``: the plan requests of SkipVLA
episodes. For each task (``--tasks``) and layout seed 2001.. (those of ``bench e2e``) the scripted expert
(STAND-IN) runs its episode in-process; the requests are its start, and each gripper toggle read with the
arbiter's hysteresis (``core.indicator``; a release once the fingers rest, as the arbiter waits for them), with
the boxes then (``--boxes``: with ``detector`` the frame is rendered with the arm where it is, the detector
drops the points of the arm, the gripper and what it holds, and its boxes are tracked over frames at 2 Hz of
sim time, a box hidden behind the arm remembered, as in the graph: :class:`DetectedBoxes`) and, as target, the
top box at the next skill's object: the block nearest the TCP at the next close, or the top of what lies under
it at the next release (or at the episode's end). The expert comparison is for random starts only.

The scene generator is checked too: a target whose hover pose has no collision-free IK solution over
every yaw and 32 seeds is the generator's failure, reported and left out of the success rate.

Duration against the scripted expert (STAND-IN): the expert's transit for the same start and target
(its ``to_block`` / ``to_place`` phases at ``speed=1``, up to the sample where its TCP reaches the same
hover position) against the planner's trajectory duration; the ratio is planner / expert.

Times: ``total_ms_*`` and ``stage_ms_p50`` are wall time of the planning thread (what a request waits);
``cpu_ms_*`` its CPU time (``time.thread_time``), which other processes on a shared machine do not inflate.

Goal on this CPU: success >= 98 %, total p50 <= 10 ms, p95 <= 30 ms. Last line:
``{"bench": "planner", "success": ..., "total_ms_p50": ..., "total_ms_p95": ..., "stage_ms_p50": {...},
"duration_ratio_vs_expert": ..., "cpu_ms_p50": ..., ...}``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np


def aabb(obj) -> np.ndarray:
    """Centroid and axis-aligned extents [6] of a stand-in SimObject in the base frame."""
    from scipy.spatial.transform import Rotation

    extents = np.abs(Rotation.from_quat(obj.quat_xyzw).as_matrix()) @ obj.size
    return np.concatenate([obj.position, extents])


class DetectedBoxes:
    """The graph's boxes on the stand-in (``--boxes detector``): the geometric detector core on the workspace
    frame rendered with the arm where it is (the points of the arm, the gripper and what it holds dropped), its
    boxes tracked as box_detector tracks them: a box hidden behind the arm is remembered
    (``core.detection.hidden``). :meth:`watch`, called as the episode runs, detects a frame every
    ``1 / rate_hz`` s of sim time, as box_detector does; calling the object detects one at once."""

    def __init__(self, rate_hz: float = 2.0):
        from skipvla_ros.core.arm_boxes import ArmBoxes
        from skipvla_ros.core.detection import BoxTracker, Detector, DetectorConfig, make_mask_source

        self.period = 1.0 / rate_hz
        self.detector = Detector(make_mask_source("geometric"), DetectorConfig(stride=1))
        self.arm = ArmBoxes()
        self.tracker = BoxTracker()
        self.camera, self.next = None, 0.0

    def reset(self) -> None:
        self.tracker.reset()
        self.next = 0.0

    def watch(self, sim) -> None:
        if sim.time >= self.next:
            self(sim)

    def __call__(self, sim) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Boxes [K, 6] (those seen, then those remembered), their footprint yaws [K] and sides [K, 2]."""
        from skipvla_ros.core import robot_model
        from skipvla_ros.core.detection import CameraModel, hidden

        if self.camera is None:
            self.camera = CameraModel(320, 240, *sim.intrinsics(320, 240))
        self.next = sim.time + self.period
        rgb, depth = sim.render_workspace(self.camera.width, self.camera.height)
        T = sim.workspace_extrinsics()
        exclude = self.arm.at(dict(zip(robot_model.ALL_JOINTS, sim.joint_positions())))
        found = self.detector.detect(depth, self.camera, T, rgb=rgb, exclude_boxes=exclude)
        _, found = self.tracker.update(found, lambda b: hidden(b, depth, self.camera, T, exclude))
        found = found + list(self.tracker.remembered.values())
        sides = np.array([b.sides if b.sides is not None else [np.nan, np.nan] for b in found]).reshape(-1, 2)
        return np.array([[*b.center, *b.extents] for b in found]).reshape(-1, 6), np.array([b.yaw for b in found]), sides

    def close(self) -> None:
        self.arm.close()


def random_start(rng, planner, boxes, target: int, held: int | None, opening: float, tries: int = 5000):
    """A collision-free start [7] in the workspace; with ``held``, that box is moved to the TCP first.
    Returns (q [7], boxes)."""
    from skipvla_ros.core import planning as pl

    lo, hi = planner.kin.lower, planner.kin.upper
    for _ in range(tries):
        q = rng.uniform(lo, hi)
        tcp, _ = planner.kin.fk(q)
        r, az = np.hypot(tcp[0], tcp[1]), np.arctan2(tcp[1], tcp[0])
        if not (0.12 <= r <= 0.5 and abs(az) <= 1.6 and 0.05 <= tcp[2] - planner.config.table_height <= 0.45):
            continue
        scene = boxes.copy()
        if held is not None:
            scene[held, :3] = tcp - np.array([0.0, 0.0, 0.004])
        ctx = pl.PlanningContext(pl.PlanRequest(np.append(q, opening), scene, target), planner.config, planner)
        try:
            pl.check_request(ctx)
            pl.load_scene(ctx)
        except pl.PlanningError:
            continue
        if planner.world.valid(ctx.q_start):
            return np.append(q, opening), scene
    raise RuntimeError("no collision-free start state found")


def reachable(kin, world_planner, box, clearance: float, rng) -> bool:
    """The scene generator's check: a collision-free IK solution of the hover pose over all four yaws
    and 32 seeds (with the scene already loaded in ``world_planner``)."""
    from skipvla_ros.core import planning as pl

    for yaw in (0.0, np.pi / 2, np.pi, -np.pi / 2):
        pos, quat = pl.hover_pose(box, clearance, yaw)
        for seed in [world_planner.posture_seed(pos, yaw)] + [None] * 31:
            seeds = [seed] if seed is not None else [rng.uniform(kin.lower, kin.upper)]
            q = kin.ik(pos, quat, seeds=seeds, n_seeds=1, pos_tol=pl.IK_POS_TOL, rot_tol=pl.IK_ROT_TOL)
            if q is not None and world_planner.world.valid(q):
                return True
    return False


def truth_boxes(sim) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Boxes [K, 6] of the stand-in's ground truth (:func:`aabb`), their footprint yaws [K] (the detector's
    convention: the sides' yaw in [-pi/4, pi/4)) and sides [K, 2] (along that yaw and across)."""
    from scipy.spatial.transform import Rotation

    objects = sim.objects()
    yaws = np.array([Rotation.from_quat(o.quat_xyzw).as_euler("xyz")[2] for o in objects])
    footprint = (yaws + np.pi / 4) % (np.pi / 2) - np.pi / 4
    turned = np.round((yaws - footprint) / (np.pi / 2)).astype(int) % 2 == 1     # a quarter turn: sides swap
    sides = np.array([o.size[[1, 0]] if t else o.size[:2] for o, t in zip(objects, turned)]).reshape(-1, 2)
    return np.array([aabb(o) for o in objects]), footprint, sides


def toggle_requests(task: str, seed: int, sim, boxes_of=truth_boxes, watch=None) -> list[tuple]:
    """The plan requests of a SkipVLA episode of ``task`` on layout ``seed`` (see the module's doc), the
    boxes from ``boxes_of(sim)`` (boxes [K, 6], yaws [K], sides [K, 2]) at each, ``watch(sim)`` called after every action:
    (label, the target's name, whether a block is held, ``PlanRequest``, or None where no box lies at the
    target) each."""
    from skipvla_ros.core import arbitration as arb
    from skipvla_ros.core import indicator as ind
    from skipvla_ros.core import robot_model
    from skipvla_ros.core.planning import PlanRequest
    from skipvla_ros.standins.expert import ScriptedExpert, run_episode

    sim.reset(seed)
    gripper = ind.Indicator().gripper
    gripper.update(sim.joint_positions()[6])
    # each with the gripper's set-point the arbiter's request carries: none at the start, its lower limit after a
    # grasp (the hand-over closes the gripper to it), the last chunk's (the expert's action) after a release
    states = [("start", sim.joint_positions(), sim.objects(), sim.tcp_pose()[0], boxes_of(sim), None)]
    fingers = ind.FingerRest()
    released_at = None    # read open then, the fingers not yet at rest
    lower = float(robot_model.joint_limits().lower[-1])

    def on_action(action) -> None:
        nonlocal released_at
        if watch is not None:
            watch(sim)
        q, now = sim.joint_positions(), sim.time
        fingers.update(float(q[6]), now)
        was = gripper.closed
        if gripper.update(q[6]) != was:
            released_at = None if gripper.closed else now
            if gripper.closed:
                states.append(("close", q, sim.objects(), sim.tcp_pose()[0], boxes_of(sim), lower))
        elif released_at is not None and (fingers.at_rest(now, arb.RELEASE_STILL_S)
                                          or now - released_at >= arb.RELEASE_WAIT_S):
            released_at = None
            states.append(("release", q, sim.objects(), sim.tcp_pose()[0], boxes_of(sim), float(action[6])))

    expert = ScriptedExpert(task, control_rate_hz=30.0)
    try:
        run_episode(sim, expert, on_action=on_action, stop_at_success=False)
    finally:
        expert.close()
    tcp_next = [state[3] for state in states[1:]] + [sim.tcp_pose()[0]]
    requests = []
    last = None       # the box the request before went to, as the planner node passes it (as if it succeeded)
    for k, (event, q, objects, tcp, (boxes, yaws, sides), setpoint) in enumerate(states):
        nxt = tcp_next[k]
        names = [o.name for o in objects]
        held = int(np.argmin([np.linalg.norm(o.position - tcp) for o in objects])) if event == "close" else None
        others = [i for i in range(len(objects)) if i != held]
        if event == "close":      # the place: the top of what lies under the TCP at the release
            under = [i for i in others if np.linalg.norm(objects[i].position[:2] - nxt[:2]) < 0.03]
            target = (max(under, key=lambda i: objects[i].position[2]) if under else
                      min(others, key=lambda i: np.linalg.norm(objects[i].position[:2] - nxt[:2])))
        elif k + 1 < len(states):  # the next grasp: the block nearest the TCP at the close
            target = min(others, key=lambda i: np.linalg.norm(objects[i].position - nxt))
        else:                      # the last release: the episode is done
            continue
        at = [i for i in range(len(boxes)) if np.linalg.norm(boxes[i, :2] - objects[target].position[:2]) < 0.03]
        box = max(at, key=lambda i: boxes[i, 2] + boxes[i, 5] / 2) if at else None    # the top one there
        requests.append((f"{task} {seed} {event} {k}", names[target], held is not None,
                         None if box is None else PlanRequest(q, boxes, box, yaws, sides, setpoint, last)))
        last = None if box is None else boxes[box].copy()
    return requests


def expert_duration(expert_cls, kin, q_start, objects, colour: str, hover_pos, rate: float = 100.0) -> float | None:
    """Seconds the scripted expert takes from ``q_start`` until its TCP is within 3 mm of ``hover_pos``
    (None if it never gets there within 20 s)."""
    expert = expert_cls("single", colour=colour, control_rate_hz=rate)
    try:
        samples = expert.chunk(q_start, objects, int(20 * rate))
    finally:
        expert.close()
    for i, q in enumerate(samples):
        if np.linalg.norm(kin.fk(q[:6])[0] - hover_pos) < 0.003:
            return (i + 1) / rate
    return None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="skipvla bench planner", description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="20 scenes instead of 200 (toggles: 2 seeds per task, not 20)")
    parser.add_argument("--scenes", type=int, default=None, help="scenes (toggles: layout seeds per task)")
    parser.add_argument("--starts", choices=("random", "toggles"), default="random",
                        help="random collision-free starts, or the requests of the expert's episodes (see above)")
    parser.add_argument("--tasks", default="single,multi,stack", help="toggles: the tasks (comma-separated)")
    parser.add_argument("--no-expert", action="store_true", help="skip the expert duration comparison")
    parser.add_argument("--boxes", choices=("truth", "detector"), default="truth",
                        help="ground-truth boxes, or the geometric detector core on a rendered frame")
    parser.add_argument("--velocity-scale", type=float, default=None, help="planner velocity_scale (default: core's)")
    parser.add_argument("--acceleration-scale", type=float, default=None, help="planner acceleration_scale")
    args = parser.parse_args(argv)
    n_scenes = args.scenes or {"random": (200, 20), "toggles": (20, 2)}[args.starts][args.quick]

    from skipvla_ros.core import planning as pl
    from skipvla_ros.core.kinematics import Kinematics
    from skipvla_ros.standins.expert import ScriptedExpert
    from skipvla_ros.standins.yam_sim import BLOCK_SIZE, COLOURS, SimObject, YamSim

    scales = {k: v for k, v in (("velocity_scale", args.velocity_scale), ("acceleration_scale", args.acceleration_scale))
              if v is not None}
    planner = pl.Planner(pl.PlannerConfig(**scales))
    checker = Kinematics(seed=123)
    if args.boxes == "detector":
        from skipvla_ros.bench.detector import sim_camera

        camera_config, boxes_of = sim_camera(), DetectedBoxes()
    else:
        camera_config, boxes_of = None, truth_boxes
    tracked = boxes_of if isinstance(boxes_of, DetectedBoxes) else None
    sim = YamSim("single", seed=0, camera_config=camera_config)
    rng = np.random.default_rng(2024)
    colours = list(COLOURS)
    rows, generator_failures, detector_misses = [], [], []

    def add_row(scene, target: str, held: bool, response) -> dict:
        row = {"scene": scene, "target": target, "held": held, "result": response.result.value,
               "message": response.message, "stage_ms": response.stage_ms, "stage_cpu_ms": response.stage_cpu_ms,
               "total_ms": response.total_ms, "planner": response.context.planner_used}
        if response.success:
            row["duration_s"] = response.trajectory.duration
        rows.append(row)
        print(f"[planner] scene {scene}: {row['result']} {row['total_ms']:.1f} ms ({row['planner']})"
              f" {row['message'] if not response.success else ''}", file=sys.stderr, flush=True)
        return row

    if args.starts == "toggles":
        for task in args.tasks.split(","):
            task_sim = YamSim(task, seed=2001, camera_config=camera_config)
            for seed in range(2001, 2001 + n_scenes):
                if tracked:
                    tracked.reset()
                for label, target, held, request in toggle_requests(task, seed, task_sim, boxes_of,
                                                                    tracked.watch if tracked else None):
                    if request is None:
                        detector_misses.append({"scene": label, "missed": [target]})
                    else:
                        add_row(label, target, held, planner.plan(request))
            task_sim.close()
    else:
        for scene in range(n_scenes):
            sim.reset(scene)
            objects = sim.objects()
            names = [o.name for o in objects]
            if scene % 2 == 0:
                colour = colours[scene // 2 % len(colours)]
                target, held, opening = f"{colour}_block", None, 0.094
            else:
                colour = "red"
                target, held, opening = "box", "red_block", BLOCK_SIZE
            position = {o.name: o.position for o in objects}
            if tracked:
                tracked.reset()
            boxes, *_ = boxes_of(sim)
            if args.boxes == "truth":
                target, held = names.index(target), None if held is None else names.index(held)
            else:
                nearest = {n: int(np.argmin(np.linalg.norm(boxes[:, :2] - position[n][:2], axis=1))) if len(boxes) else -1
                           for n in (target, held) if n is not None}
                missed = [n for n, k in nearest.items() if k < 0 or np.linalg.norm(boxes[k, :2] - position[n][:2]) > 0.03]
                if missed:
                    detector_misses.append({"scene": scene, "missed": missed, "boxes": len(boxes)})
                    continue
                target, held = nearest[target], None if held is None else nearest[held]
            target_name = (lambda k: names[k]) if args.boxes == "truth" else (lambda k: f"detected box {k}")
            q_start, scene_boxes = random_start(rng, planner, boxes, target, held, opening)
            request = pl.PlanRequest(q_start, scene_boxes, target)
            response = planner.plan(request)
            if response.result is not pl.Result.SUCCESS and response.result is not pl.Result.INVALID_START:
                if not reachable(checker, planner, scene_boxes[target], planner.config.clearance, rng):
                    generator_failures.append({"scene": scene, "target": target_name(target), "reason": response.message})
                    continue
            row = add_row(scene, target_name(target), held is not None, response)
            if response.success and not args.no_expert:
                objs = objects
                if held is not None:
                    tcp, _ = planner.kin.fk(q_start[:6])
                    o = objects[names.index("red_block")]
                    objs = [SimObject(x.name, x.kind, x.colour, tcp - np.array([0, 0, 0.004]), x.quat_xyzw, x.size)
                            if x is o else x for x in objects]
                row["expert_s"] = expert_duration(ScriptedExpert, planner.kin, q_start, objs, colour, response.hover[0])

    ok = [r for r in rows if r["result"] == "success"]
    totals = np.array([r["total_ms"] for r in rows])
    cpu_totals = np.array([sum(r["stage_cpu_ms"].values()) for r in rows])
    stages = [name for name, _ in pl.PIPELINE]

    def p50(key, name):
        vals = [r[key][name] for r in rows if name in r[key]]
        return round(float(np.median(vals)), 3) if vals else None

    ratios = [r["duration_s"] / r["expert_s"] for r in ok if r.get("expert_s")]
    out = {
        "bench": "planner",
        "success": round(len(ok) / max(1, len(rows)), 4),
        "total_ms_p50": round(float(np.percentile(totals, 50)), 2),
        "total_ms_p95": round(float(np.percentile(totals, 95)), 2),
        "stage_ms_p50": {s: p50("stage_ms", s) for s in stages},
        "duration_ratio_vs_expert": round(float(np.median(ratios)), 3) if ratios else None,
        "cpu_ms_p50": round(float(np.percentile(cpu_totals, 50)), 2),
        "cpu_ms_p95": round(float(np.percentile(cpu_totals, 95)), 2),
        "scenes": len(rows),
        "boxes": args.boxes,
        "starts": args.starts,
        "generator_failures": generator_failures,
        "detector_misses": detector_misses,
        "failures": [{k: r[k] for k in ("scene", "target", "result", "message")} for r in rows if r not in ok],
        "direct_share": round(sum(r["planner"] == "direct" for r in ok) / max(1, len(ok)), 3),
        "duration_s_p50": round(float(np.median([r["duration_s"] for r in ok])), 3) if ok else None,
        "duration_s_mean": round(float(np.mean([r["duration_s"] for r in ok])), 3) if ok else None,
        "expert_s_p50": round(float(np.median([r["expert_s"] for r in ok if r.get("expert_s")])), 3) if ratios else None,
        "expert_compared": len(ratios),
        "velocity_scale": planner.config.velocity_scale, "acceleration_scale": planner.config.acceleration_scale,
        "load_average": round(os.getloadavg()[0], 2),
        "note": f"PyBullet YAM and scripted expert are stand-ins; boxes from {'the ground truth' if args.boxes == 'truth' else 'the geometric detector core'}"
                f"; starts {'random' if args.starts == 'random' else 'from the expert episodes of ' + args.tasks}",
    }
    planner.close()
    checker.close()
    sim.close()
    if tracked:
        tracked.close()
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
