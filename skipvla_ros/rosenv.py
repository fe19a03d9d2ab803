"""The environment of every process the project starts (nodes, benchmarks, tests).

One place decides it: the ament prefix (so that a pip install in a venv finds its own messages and our
``share/`` files), discovery limited to this machine, the shipped FastDDS profile, and a ROS domain id
from the caller or a free one. No rclpy import here: the runner uses it before any node exists.
"""

from __future__ import annotations

import fcntl
import os
import random
import socket
import sys
import tempfile
from pathlib import Path

PACKAGE = "skipvla_ros"
FASTDDS_PROFILE = "fastdds.xml"
# Domain ids that leave the default RTPS port ranges valid on Linux (7400 + 250 * id + offsets < 32768).
DOMAIN_RANGE = (1, 101)
_LOCK_DIR = Path(tempfile.gettempdir()) / "skipvla_ros_domains"
_held_locks: dict[int, int] = {}


def share_dir() -> Path:
    """``share/skipvla_ros`` of the install this module belongs to (a venv, colcon's install/ or /opt/ros)."""
    for prefix in [sys.prefix, *os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)]:
        candidate = Path(prefix) / "share" / PACKAGE
        if (candidate / "package.xml").is_file():
            return candidate
    # Running from a source checkout that is not installed: the repository root holds the same files.
    here = Path(__file__).resolve().parent.parent
    if (here / "package.xml").is_file():
        return here
    raise FileNotFoundError(f"share/{PACKAGE} not found under {sys.prefix} or AMENT_PREFIX_PATH: install the package")


def config_path(name: str) -> Path:
    """A file of ``config/`` (a params file, the FastDDS profile), as installed."""
    path = Path(name)
    if path.is_file():
        return path.resolve()
    path = share_dir() / "config" / name
    if not path.is_file():
        raise FileNotFoundError(f"no config file {name!r} in {share_dir() / 'config'}")
    return path


def _domain_ports(domain_id: int) -> range:
    """The RTPS ports of a domain (port base 7400, domain gain 250): discovery multicast at the base, then the
    unicast pair of each participant p at base + 10 + 2 p (metatraffic) and + 11 (user), up to the next domain."""
    base = 7400 + 250 * domain_id
    return range(base, base + 250)


def _domain_ports_free(domain_id: int) -> bool:
    """No process of this machine holds a UDP port of the domain. The shipped profile keeps UDPv4 on 127.0.0.1,
    so every participant of ours binds its unicast pair: all of them are checked, not only the first ones (a
    graph's first participants can be gone while a later one, and its latched publishers, still live)."""
    for port in _domain_ports(domain_id):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            try:
                sock.bind(("127.0.0.1", port))
            except OSError:
                return False
    return True


def _locked(path: Path) -> bool:
    try:
        with open(path, "ab") as f:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return True
    return False


def clear_stale_shm_ports(domain_id: int, shm_dir: Path = Path("/dev/shm")) -> list[str]:
    """Remove the FastDDS shared-memory ports of a domain that no live process holds; returns the names removed.

    A process killed with SIGKILL leaves its ports (``fastrtps_port<N>``, the lock ``_el``/``_sl``, the mutex
    ``sem.fastrtps_port<N>_mutex``). A participant started later on the same port number opens that leftover,
    and FastDDS may judge it a zombie and rebuild it under writers that still use the old one, which leaves the
    participant deaf for tens of seconds (eProsima/Fast-DDS#5053, #5469). Only for a domain this process has
    just found free, so no writer of ours is left; a port whose lock file is held (FastDDS holds it for the
    life of the port's owner, the test of ``fastdds shm clean``) stays."""
    removed = []
    if not shm_dir.is_dir():
        return removed
    for port in _domain_ports(domain_id):
        name = f"fastrtps_port{port}"
        files = [shm_dir / name, shm_dir / f"{name}_el", shm_dir / f"{name}_sl", shm_dir / f"sem.{name}_mutex"]
        if any(f.exists() for f in files) and not any(_locked(f) for f in files[1:3] if f.exists()):
            for f in files:
                try:
                    f.unlink()
                    removed.append(f.name)
                except FileNotFoundError:
                    pass
    return removed


def free_domain_id(rng: random.Random | None = None) -> int:
    """A ROS domain id that no other process of this machine holds (a lock file per id, kept for the life
    of this process) and whose ports are free, so that concurrent test runs never see each other. The
    domain's leftover shared-memory ports (of processes killed earlier) are removed."""
    rng = rng or random.Random()
    _LOCK_DIR.mkdir(parents=True, exist_ok=True)
    ids = list(range(*DOMAIN_RANGE))
    rng.shuffle(ids)
    for domain_id in ids:
        if domain_id in _held_locks:
            continue
        fd = os.open(_LOCK_DIR / f"{domain_id}.lock", os.O_CREAT | os.O_RDWR, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        if _domain_ports_free(domain_id):
            _held_locks[domain_id] = fd
            clear_stale_shm_ports(domain_id)
            return domain_id
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)
    raise RuntimeError(f"no free ROS domain id in {DOMAIN_RANGE}")


def release_domain_id(domain_id: int) -> None:
    fd = _held_locks.pop(domain_id, None)
    if fd is not None:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def caller_domain_id(explicit: int | None = None) -> int:
    """The domain of a tool that joins a running graph: ``explicit`` (``--domain-id``), else the caller's
    ``ROS_DOMAIN_ID``, else 0 (ROS's default). ValueError, with the reason, for one ROS would not take."""
    if explicit is None:
        value = os.environ.get("ROS_DOMAIN_ID", "").strip()
        try:
            explicit = int(value) if value else 0
        except ValueError:
            raise ValueError(f"ROS_DOMAIN_ID {value!r} is not a number") from None
    if not 0 <= explicit <= 232:
        raise ValueError(f"ROS domain id {explicit}: 0 to 232 (ROS 2's range on Linux)")
    return explicit


def ros_environment(domain_id: int | None = None, base: dict[str, str] | None = None) -> dict[str, str]:
    """The environment for a process of the graph.

    ``domain_id``: explicit id; else ``ROS_DOMAIN_ID`` of ``base`` (the caller's); else a free one.
    """
    env = dict(os.environ if base is None else base)
    prefixes = [p for p in env.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    if (Path(sys.prefix) / "share" / "ament_index").is_dir() and sys.prefix not in prefixes:
        prefixes.insert(0, sys.prefix)
    env["AMENT_PREFIX_PATH"] = os.pathsep.join(prefixes)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(config_path(FASTDDS_PROFILE))
    env["FASTDDS_DEFAULT_PROFILES_FILE"] = env["FASTRTPS_DEFAULT_PROFILES_FILE"]
    if domain_id is None:
        domain_id = int(env["ROS_DOMAIN_ID"]) if env.get("ROS_DOMAIN_ID") else free_domain_id()
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env.setdefault("PYTHONUNBUFFERED", "1")
    # Logs line-buffered, with the time and the node name (ROS 2's default format), so that a runner's merged
    # output stays readable and the arbiter's switches can be timed from its log.
    env.setdefault("RCUTILS_LOGGING_BUFFERED_STREAM", "1")
    env.setdefault("RCUTILS_CONSOLE_OUTPUT_FORMAT", "[{severity}] [{time}] [{name}]: {message}")
    # Ultralytics writes a settings file on import; keep it out of the user's home.
    env.setdefault("YOLO_CONFIG_DIR", str(Path(tempfile.gettempdir()) / "skipvla_ros_ultralytics"))
    env.setdefault("HF_HUB_OFFLINE", "1")
    return env


def apply_to_this_process(domain_id: int | None = None) -> dict[str, str]:
    """Set :func:`ros_environment` on ``os.environ`` (before ``rclpy.init``), its domain id included: for a
    process whose own participants all live in one domain (the test session, a benchmark's client)."""
    env = ros_environment(domain_id)
    os.environ.update(env)
    return env


def prepare_client(domain_id: int) -> None:
    """Set the project's environment on ``os.environ`` for an rclpy context of this process in ``domain_id``,
    which the caller passes to ``rclpy.init``: everything but ``ROS_DOMAIN_ID`` itself. A graph of this
    process whose domain was found free (and locked) must not leave its id behind as the caller's own: a later
    graph would take it up unlocked, after the first had released it to other processes."""
    env = ros_environment(domain_id)
    del env["ROS_DOMAIN_ID"]
    os.environ.update(env)
