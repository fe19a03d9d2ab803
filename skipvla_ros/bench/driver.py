"""``skipvla bench driver``: the ``yam_driver`` control loop in the I2RT SDK's sim mode (MuJoCo SimRobot).

Starts ``yam_driver`` with ``sim: true`` as its own process and measures, through the topics:

- ``rate_hz``, ``jitter_ms_p99``: the control loop's rate and period jitter (|interval - 1/rate_hz|,
  99th percentile) from the header stamps of /joint_states, which the loop takes each tick (so transport
  delays do not count); the driver's own figures from /diagnostics beside them;
- ``cmd_latency_ms_p50`` (and p99): command-to-motion latency, from the stamp of a small JointTrajectory
  step (joint1, 10 mrad) to the stamp of the first /joint_states that shows the joint moving: DDS delivery,
  the driver's callback, the wait for the next control tick (up to one period; commands are sent at a
  random phase of the loop) and the SDK call. In sim
  mode the SDK sets the joints to the set-point at once; on the real arm the motors' response adds to it.

Last line: ``{"bench": "driver", "rate_hz": ..., "jitter_ms_p99": ..., "cmd_latency_ms_p50": ..., ...}``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time

import numpy as np

from skipvla_ros.bench import positive

READY = [0.0, 1.0, 1.0, -1.5, 0.0, -1.5, 0.05]   # joint1..joint6 [rad], gripper [m]
STEP = 0.01          # [rad] joint1 per latency trial
STEP_TIME = 0.02     # [s] (0.5 rad/s)


def measure(seconds: float, trials: int, rate_hz: float, log_dir: str, realtime_priority: int = 0) -> dict:
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState
    from trajectory_msgs.msg import JointTrajectory

    from skipvla_ros import conversions, rosenv, topics
    from skipvla_ros.core import robot_model
    from skipvla_ros.runner import Graph

    rosenv.apply_to_this_process()
    overrides = {"yam_driver": {"sim": True, "sim_initial_positions": READY, "rate_hz": rate_hz,
                                "realtime_priority": realtime_priority}}
    with Graph("sim.yaml", log_dir=log_dir, overrides=overrides) as graph:
        tic = time.monotonic()
        graph.start("yam_driver")
        startup_s = time.monotonic() - tic
        with graph.client("bench_driver") as ros:
            js = ros.subscribe(topics.JOINT_STATES, JointState, maxlen=200_000)
            diag = ros.subscribe(topics.DIAGNOSTICS, DiagnosticArray, qos="events", maxlen=100)
            arm = ros.publisher(topics.ARM_COMMAND, JointTrajectory)
            ros.wait_for_subscribers(arm)
            js.wait(timeout=10)
            time.sleep(1.0)   # past start-up transients

            js.clear()
            time.sleep(seconds)
            stamps = np.array([conversions.from_time(m.header.stamp) for m in js.messages])
            if stamps.size < 2:
                raise TimeoutError(f"{stamps.size} joint state(s) from yam_driver in {seconds:g} s; see {log_dir}")
            periods = np.diff(stamps)
            jitter = np.abs(periods - 1.0 / rate_hz) * 1e3

            latencies = []
            rng = np.random.default_rng(0)
            for k in range(trials):
                q = conversions.joint_positions(js.wait(timeout=2, new=True), robot_model.ARM_JOINTS)
                time.sleep(rng.uniform(0.0, 1.0 / rate_hz))   # send at a random phase of the control loop
                sign = 1.0 if k % 2 == 0 else -1.0
                stamp = ros.now().to_msg()
                sent = conversions.from_time(stamp)
                arm.publish(conversions.trajectory_msg(robot_model.ARM_JOINTS, [STEP_TIME],
                                                       [q + sign * STEP * np.eye(6)[0]], stamp=stamp))
                try:
                    moved = js.wait(lambda m: abs(m.position[0] - q[0]) > 1e-6
                                    and conversions.from_time(m.header.stamp) > sent, timeout=2)
                    latencies.append(conversions.from_time(moved.header.stamp) - sent)
                except TimeoutError:
                    pass
                time.sleep(0.05 + STEP_TIME)
            status = next(s for s in diag.wait(timeout=3, new=True).status if s.name.startswith("yam_driver"))
            own = {kv.key: kv.value for kv in status.values}
    lat = np.array(latencies) * 1e3
    return {
        "bench": "driver",
        "rate_hz": round(float((len(stamps) - 1) / (stamps[-1] - stamps[0])), 2),
        "jitter_ms_p99": round(float(np.percentile(jitter, 99)), 3),
        "cmd_latency_ms_p50": round(float(np.percentile(lat, 50)), 2) if lat.size else None,
        "cmd_latency_ms_p99": round(float(np.percentile(lat, 99)), 2) if lat.size else None,
        "jitter_ms_max": round(float(jitter.max()), 3),
        "latency_trials": f"{lat.size}/{trials}",
        "driver_loop_rate_hz": float(own["loop_rate_hz"]), "driver_jitter_ms_p99": float(own["jitter_ms_p99"]),
        "sdk_call_ms_p99": float(own["sdk_call_ms_p99"]), "startup_s": round(startup_s, 2),
        "rate_setting_hz": rate_hz, "realtime_priority": realtime_priority, "seconds": seconds,
        "mode": "I2RT SDK sim (MuJoCo SimRobot); the real arm's motors add their response",
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="skipvla bench driver", description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="5 s and 20 latency trials instead of 30 s and 200")
    parser.add_argument("--seconds", type=positive(float), default=None, help="joint states to collect for rate and jitter")
    parser.add_argument("--trials", type=positive(int), default=None, help="command-to-motion latency trials")
    parser.add_argument("--rate", type=positive(float), default=100.0, help="the driver's rate_hz")
    parser.add_argument("--realtime-priority", type=int, default=0,
                        help="the driver's realtime_priority (SCHED_FIFO of its control loop; 0: off)")
    args = parser.parse_args(argv)
    seconds = args.seconds or (5.0 if args.quick else 30.0)
    trials = args.trials or (20 if args.quick else 200)
    result = measure(seconds, trials, args.rate, tempfile.mkdtemp(prefix="skipvla_bench_driver_"),
                     args.realtime_priority)
    print(json.dumps(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
