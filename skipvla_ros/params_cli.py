"""``skipvla params [NODE ...]``: every node's parameters with default and help, as a Markdown table (what
``ros2 param describe`` shows on a ROS install, readable without one)."""

from __future__ import annotations

import dataclasses
import importlib
import inspect

from skipvla_ros import params

NODES = ("sim_arm", "yam_driver", "camera_bridge", "box_detector", "vla", "planner", "arbiter", "recorder")


def node_params(name: str) -> type | None:
    module = importlib.import_module(f"skipvla_ros.nodes.{name}")
    found = [obj for _, obj in inspect.getmembers(module, inspect.isclass)
             if dataclasses.is_dataclass(obj) and obj.__name__.endswith("Params") and obj.__module__ == module.__name__]
    return found[0] if found else None


def add_arguments(parser) -> None:
    parser.add_argument("nodes", nargs="*", metavar="NODE", help=f"nodes (default: all of {', '.join(NODES)})")


def run_cli(args) -> int:
    unknown = [name for name in args.nodes if name not in NODES]
    if unknown:
        raise ValueError(f"no node {', '.join(unknown)}: one of {', '.join(NODES)}")
    for name in args.nodes or NODES:
        cls = node_params(name)
        if cls is None:
            continue
        print(f"\n### `{name}`\n\n| parameter | default | meaning |\n|---|---|---|")
        for pname, default, help_text in params.describe(cls):
            print(f"| `{pname}` | `{default!r}` | {help_text} |")
    return 0
