"""``skipvla``: the command line, thin over the library.

    skipvla run CONFIG [--nodes a,b] [--duration S]   start a set of nodes (see skipvla_ros.runner)
    skipvla bench NAME [--quick] [...]                 a benchmark of skipvla_ros/bench (``all``: each)
    skipvla <command> ...                              the commands registered in COMMANDS

Each registered command is a module with ``add_arguments(parser)`` and ``run_cli(args) -> int`` (or
``module:name``, an object of that module with the two, for a module serving several commands); it is
imported only when it is asked for, so that ``skipvla --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys

# command -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("skipvla_ros.demo", "run the graph on the PyBullet stand-in and print what happened (make demo)"),
    "params": ("skipvla_ros.params_cli", "every node's parameters with default and help (Markdown)"),
    "report": ("skipvla_ros.report", "the paper's table and CDF plot from the recorder's episodes, per task and mode"),
    # Watching a running graph (what ros2 topic echo does on a ROS install)
    "echo": ("skipvla_ros.monitor:echo", "print a topic's messages field by field, like ros2 topic echo"),
    "status": ("skipvla_ros.monitor:status", "the operator's screen: mode, episode, queries, last switch"),
    "calibrate-camera": ("skipvla_ros.calibrate", "the workspace camera's extrinsics from a ChArUco board on the"
                         " gripper (eye-to-hand; moves the arm)"),
    # VLA (issue 4)
    "make-tiny-policy": ("skipvla_ros.vla.cli", "build a tiny SmolVLA checkpoint offline (test asset, random weights)"),
    # Target scorer (issue 5)
    "record": ("skipvla_ros.training.record", "record scripted sim expert (stand-in) demonstrations as a LeRobotDataset"),
    "label": ("skipvla_ros.training.label", "target labels at gripper events (boxes from the detector core)"),
    "train-scorer": ("skipvla_ros.training.train_scorer", "train the target scorer on frozen VL tokens of a policy"),
    "dataset-from-bags": ("skipvla_ros.training.from_bags",
                          "the recorder's episode bags (observation, joint states) as a LeRobotDataset to label"),
}

import skipvla_ros.bench as _bench_pkg  # noqa: E402  (a namespace of benchmark modules)


def bench_names() -> list[str]:
    return sorted(m.name for m in pkgutil.iter_modules(_bench_pkg.__path__) if not m.name.startswith("_"))


def _run(args) -> int:
    from skipvla_ros import runner

    nodes = [n for n in args.nodes.split(",") if n] if args.nodes else None
    return runner.run(args.config, nodes=nodes, domain_id=args.domain_id, log_dir=args.log_dir,
                      duration=args.duration)


def _bench(args) -> int:
    names = bench_names() if args.name == "all" else [args.name]
    code = 0
    for name in names:
        module = importlib.import_module(f"skipvla_ros.bench.{name}")
        argv = list(args.rest) + (["--quick"] if args.quick and "--quick" not in args.rest else [])
        code = module.main(argv) or code
    return code


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="skipvla", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("run", help="start a set of nodes as processes from a ROS params file")
    p.add_argument("config", help="a ROS params file (its top-level keys are the nodes), e.g. sim.yaml")
    p.add_argument("--nodes", help="comma-separated subset of the file's nodes, in start order")
    p.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: the caller's or a free one)")
    p.add_argument("--log-dir", default=None, help="one log file per node here (default: this terminal)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.set_defaults(func=_run)

    p = sub.add_parser("bench", help="run a benchmark; prints one JSON line last")
    p.add_argument("name", choices=bench_names() + ["all"])
    p.add_argument("--quick", action="store_true", help="a short run (minutes), as `make bench` does")
    p.add_argument("rest", nargs=argparse.REMAINDER, help="options of the benchmark")
    p.set_defaults(func=_bench)

    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text)
        p.set_defaults(func=None, module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser()
    if argv and argv[0] in COMMANDS:
        module_name, _, attr = COMMANDS[argv[0]][0].partition(":")
        module = importlib.import_module(module_name)
        if attr:
            module = getattr(module, attr)
        p = argparse.ArgumentParser(prog=f"skipvla {argv[0]}", description=COMMANDS[argv[0]][1])
        module.add_arguments(p)
        return _user_errors(p.prog, module.run_cli, p.parse_args(argv[1:]))
    args = parser.parse_args(argv)
    return _user_errors(f"skipvla {argv[0] if argv else ''}".strip(), args.func, args)


def _user_errors(prog: str, func, args) -> int:
    """``func(args)``; what the user's input makes fail foreseeably (a file that is not there or not
    writable, a value out of range, a timeout waiting on the graph) is one line and exit code 2, not a
    traceback (``SKIPVLA_DEBUG=1``: the traceback too)."""
    try:
        return int(func(args) or 0)
    except (OSError, ValueError) as exc:
        if os.environ.get("SKIPVLA_DEBUG"):
            raise
        print(f"{prog}: error: {exc} ({type(exc).__name__}; SKIPVLA_DEBUG=1 shows the traceback)", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
