"""``skipvla bench transport``: loss and latency of the graph's heavy topics between two processes.

A publisher process sends workspace-sized images (sensor QoS: best effort, keep last 2) at a camera rate
and VL latents (Float32MultiArray [T, d], reliable) at a query rate, with the project's FastDDS profile;
this process receives them and measures loss (frames never received) and latency (receipt time minus the
send time carried in the message). Last line:
``{"bench": "transport", "image_loss": ..., "image_p99_ms": ..., "latent_p99_ms": ..., ...}``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import numpy as np

from skipvla_ros import rosenv
from skipvla_ros.bench import positive

IMAGE_TOPIC = "/skipvla/bench/image"
LATENT_TOPIC = "/skipvla/bench/latent"


def _publish(args) -> int:
    import rclpy
    from sensor_msgs.msg import Image
    from std_msgs.msg import Float32MultiArray, MultiArrayDimension

    from skipvla_ros import conversions, topics
    from skipvla_ros.runner import die_with_parent

    die_with_parent()
    rclpy.init()
    node = rclpy.create_node("bench_transport_publisher")
    image_pub = node.create_publisher(Image, IMAGE_TOPIC, topics.qos("sensor"))
    latent_pub = node.create_publisher(Float32MultiArray, LATENT_TOPIC, topics.qos("events"))
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (args.height, args.width, 3), dtype=np.uint8)
    latent = rng.standard_normal(args.tokens * args.dim).astype(np.float32)
    deadline = time.monotonic() + 10.0
    while (image_pub.get_subscription_count() == 0 or latent_pub.get_subscription_count() == 0) \
            and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.05)
    time.sleep(1.0)  # let discovery settle in both directions before the first counted frame
    period = 1.0 / args.rate
    latent_every = max(1, round(args.rate / args.latent_rate))
    start = time.monotonic()
    for i in range(args.frames):
        target = start + i * period
        while time.monotonic() < target:
            time.sleep(min(0.002, max(0.0, target - time.monotonic())))
        msg = conversions.image_to_msg(image, "rgb8", node.get_clock().now().to_msg(), str(i))
        image_pub.publish(msg)
        if i % latent_every == 0:
            out = Float32MultiArray()
            out.layout.dim = [MultiArrayDimension(label=f"tokens|{i}|{time.time_ns()}", size=args.tokens,
                                                  stride=args.tokens * args.dim),
                              MultiArrayDimension(label="dim", size=args.dim, stride=args.dim)]
            out.data = conversions.float32_data(latent)
            latent_pub.publish(out)
    time.sleep(1.0)
    node.destroy_node()
    rclpy.shutdown()
    return 0


def _measure(args) -> dict:
    from sensor_msgs.msg import Image
    from std_msgs.msg import Float32MultiArray

    from skipvla_ros import conversions
    from skipvla_ros.client import RosClient

    domain = rosenv.free_domain_id()
    env = rosenv.ros_environment(domain)
    with RosClient(domain, "bench_transport_subscriber") as ros:
        image_lat: dict[int, float] = {}
        latent_lat: dict[int, float] = {}

        def on_image(msg):
            now = ros.node.get_clock().now().nanoseconds * 1e-9
            image_lat[int(msg.header.frame_id)] = now - conversions.from_time(msg.header.stamp)

        def on_latent(msg):
            _, seq, sent = msg.layout.dim[0].label.split("|")
            latent_lat[int(seq)] = (time.time_ns() - int(sent)) * 1e-9

        from skipvla_ros import topics
        ros.node.create_subscription(Image, IMAGE_TOPIC, on_image, topics.qos("sensor"))
        ros.node.create_subscription(Float32MultiArray, LATENT_TOPIC, on_latent, topics.qos("events"))
        cmd = [sys.executable, "-m", "skipvla_ros.bench.transport", "--role", "publisher",
               "--frames", str(args.frames), "--rate", str(args.rate), "--width", str(args.width),
               "--height", str(args.height), "--tokens", str(args.tokens), "--dim", str(args.dim),
               "--latent-rate", str(args.latent_rate)]
        subprocess.run(cmd, env=env, check=True, timeout=args.frames / args.rate + 60)
        time.sleep(0.5)
    rosenv.release_domain_id(domain)
    latent_sent = len(range(0, args.frames, max(1, round(args.rate / args.latent_rate))))
    img = np.array(list(image_lat.values())) * 1e3
    lat = np.array(list(latent_lat.values())) * 1e3
    return {
        "bench": "transport",
        "image_loss": round(1.0 - len(image_lat) / args.frames, 4),
        "image_mean_ms": round(float(img.mean()), 2) if img.size else None,
        "image_p99_ms": round(float(np.percentile(img, 99)), 2) if img.size else None,
        "latent_loss": round(1.0 - len(latent_lat) / latent_sent, 4),
        "latent_p99_ms": round(float(np.percentile(lat, 99)), 2) if lat.size else None,
        "frames": args.frames, "rate_hz": args.rate, "image": f"{args.width}x{args.height} rgb8",
        "latent": [args.tokens, args.dim],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="skipvla bench transport", description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="300 frames instead of 1800")
    parser.add_argument("--role", choices=("measure", "publisher"), default="measure", help=argparse.SUPPRESS)
    parser.add_argument("--frames", type=positive(int), default=None)
    parser.add_argument("--rate", type=positive(float), default=30.0, help="image rate [Hz]")
    parser.add_argument("--width", type=positive(int), default=640)
    parser.add_argument("--height", type=positive(int), default=480)
    parser.add_argument("--tokens", type=positive(int), default=177, help="latent tokens T (SmolVLA-500M: 2x64 image + 48 + 1)")
    parser.add_argument("--dim", type=positive(int), default=960, help="latent width d (SmolVLA-500M: 960)")
    parser.add_argument("--latent-rate", type=positive(float), default=5.0, help="latent rate [Hz]")
    args = parser.parse_args(argv)
    if args.frames is None:
        args.frames = 300 if args.quick else 1800
    if args.role == "publisher":
        return _publish(args)
    print(json.dumps(_measure(args)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
