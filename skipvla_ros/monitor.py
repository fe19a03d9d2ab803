"""``skipvla echo`` and ``skipvla status``: watching a running graph without a ROS install.

``skipvla echo TOPIC`` prints a topic's messages field by field, the way ``ros2 topic echo`` does on a ROS
install (this pip install has rclpy but not ros2cli): the type is read from the ROS graph unless ``--type``
names it, the subscription's QoS is chosen to match the publishers (transient local when all of them are,
so that a latched topic such as ``/skipvla/mode`` gives its last message; reliable when all of them are,
else best effort, which matches both), and each message is written in the YAML-like style of ROS 2's echo
with ``---`` after it. Long numeric arrays (an image's ``data``) are summarised as ``<N values>`` unless
``--full``; ``byte``/``octet`` fields are written as integers.

``skipvla status`` is the operator's screen: from ``/skipvla/mode`` (latched) and ``/skipvla/metrics`` (the
arbiter's ``skipvla: episode`` status, see ``nodes/arbiter.py``) the mode and how long it has lasted, the
episode and its task, VLA queries (action chunks and features-only), planner calls and fallbacks, the
planner share, the wall time, and the last switch with its reason; refreshed twice a second (the screen is
cleared only when stdout is a terminal; otherwise a snapshot is printed each time something new arrived).
``--once`` prints one snapshot and exits.

Both look at ``ROS_DOMAIN_ID`` of the caller (``--domain-id`` overrides it; unset means 0, ROS's default):
``skipvla run`` prints the id it uses. On a ROS install, ``ros2 topic echo /skipvla/mode`` and ``ros2 topic
echo /skipvla/metrics`` show the same.

:func:`format_message` and :func:`format_status` are plain functions (no rclpy).
"""

from __future__ import annotations

import array
import importlib
import json
import math
import queue
import re
import sys
import threading
import time
from types import SimpleNamespace

from skipvla_ros import rosenv

SUMMARY_THRESHOLD = 32  # numeric arrays longer than this are written as <N values> unless full
REFRESH_S = 0.5
EPISODE_STATUS = "skipvla: episode"
_CLEAR = "\x1b[H\x1b[2J"


# ---------------------------------------------------------------------------------------------------------
# Formatting (no rclpy)
# ---------------------------------------------------------------------------------------------------------
def _is_message(value) -> bool:
    return hasattr(value, "get_fields_and_field_types")


def _fields(msg) -> list[str]:
    try:
        return list(msg.get_fields_and_field_types())
    except AttributeError:
        return [s.lstrip("_") for s in getattr(msg, "__slots__", ()) if s != "_check_fields"]


_PLAIN = re.compile(r"^[A-Za-z0-9_./(+][A-Za-z0-9_ ./()\[\]<>+\-=,;'\"!?@%&*|~^$]*$")
_YAML_WORDS = {"y", "n", "yes", "no", "on", "off", "true", "false", "null", "~"}


def _string(s: str) -> str:
    """A YAML scalar for a string: plain where YAML would read it back as that string, else quoted."""
    if s == "":
        return "''"
    if any(ord(c) < 0x20 or ord(c) == 0x7F for c in s):
        return json.dumps(s)  # a double-quoted YAML scalar with escapes
    plain = bool(_PLAIN.match(s)) and s == s.strip() and s.lower() not in _YAML_WORDS and not s.startswith("-")
    if plain:   # a number, .inf / .nan, a date would be read back as one
        import yaml

        try:
            plain = yaml.safe_load(s) == s
        except Exception:   # YAMLError, or ValueError for a date that is none (2026-13-45)
            plain = False
    return s if plain else "'" + s.replace("'", "''") + "'"


def _scalar(value) -> str:
    if isinstance(value, bool) or type(value).__name__ == "bool_":
        return "true" if value else "false"
    if isinstance(value, (bytes, bytearray)):  # byte / octet: one byte each
        return str(value[0]) if len(value) == 1 else "[" + ", ".join(str(b) for b in value) + "]"
    if isinstance(value, str):
        return _string(value)
    if isinstance(value, float) or type(value).__name__.startswith("float"):
        x = float(value)
        if math.isnan(x):
            return ".nan"
        if math.isinf(x):
            return ".inf" if x > 0 else "-.inf"
        return repr(x)
    if isinstance(value, int) or type(value).__name__.startswith(("int", "uint")):
        return str(int(value))
    return str(value)


def _is_sequence(value) -> bool:
    if isinstance(value, (list, tuple, array.array)):
        return True
    return type(value).__name__ == "ndarray"


def _numeric(value) -> bool:
    if isinstance(value, array.array) or type(value).__name__ == "ndarray":
        return True
    return len(value) > 0 and all(isinstance(v, (int, float, bytes)) for v in value)


def _lines(msg, full: bool) -> list[str]:
    out: list[str] = []
    names = _fields(msg)
    if not names:
        return ["{}"]
    for name in names:
        value = getattr(msg, name)
        if _is_message(value):
            sub = _lines(value, full)
            if sub == ["{}"]:
                out.append(f"{name}: {{}}")
            else:
                out.append(f"{name}:")
                out += ["  " + line for line in sub]
        elif _is_sequence(value):
            n = len(value)
            if n == 0:
                out.append(f"{name}: []")
            elif not full and n > SUMMARY_THRESHOLD and _numeric(value):
                out.append(f"{name}: <{n} values>")
            else:
                out.append(f"{name}:")
                for item in value:
                    if _is_message(item):
                        sub = _lines(item, full)
                        out.append("- " + sub[0])
                        out += ["  " + line for line in sub[1:]]
                    else:
                        out.append("- " + _scalar(item))
        else:
            out.append(f"{name}: {_scalar(value)}")
    return out


def format_message(msg, full: bool = False) -> str:
    """A ROS message as ``ros2 topic echo`` writes it (without the trailing ``---``): one field a line in the
    order of the message definition, nested messages indented by two, sequences as ``- `` items; numeric
    arrays longer than 32 values as ``<N values>`` unless ``full``."""
    return "\n".join(_lines(msg, full))


def _f(values: dict, key: str, fmt: str = "{:.1f}", unit: str = "") -> str:
    raw = values.get(key)
    if raw in (None, ""):
        return "-"
    try:
        return fmt.format(float(raw)) + unit
    except ValueError:
        return str(raw)


def _age(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.1f} s"
    minutes, s = divmod(int(seconds), 60)
    return f"{minutes} min {s:02d} s" if minutes < 60 else f"{minutes // 60} h {minutes % 60:02d} min"


def format_status(mode: str | None, mode_for_s: float | None, mode_since_start: bool,
                  metrics: dict | None, metrics_age_s: float | None, domain_id: int | None = None,
                  clock: str | None = None) -> str:
    """The operator's screen as text.

    ``mode``: the last ``/skipvla/mode`` (None: none seen). ``mode_for_s``: how long it has been that mode as
    seen by this monitor; ``mode_since_start``: the monitor saw it from its first (latched) message, so the
    mode has lasted at least that long. ``metrics``: the key/values of the arbiter's ``skipvla: episode``
    status (None: none yet, i.e. no episode since the arbiter started, or none arrived yet).
    """
    head = "skipvla status"
    if domain_id is not None:
        head += f"  ROS_DOMAIN_ID={domain_id}"
    if clock:
        head += f"  {clock}"
    rows: list[tuple[str, str]] = []
    if mode is None:
        shown = (metrics or {}).get("mode")
        rows.append(("mode", f"{shown} (from /skipvla/metrics)" if shown else "- (no /skipvla/mode yet)"))
    else:
        lasted = ""
        if mode_for_s is not None:
            lasted = f"  for {'>= ' if mode_since_start else ''}{_age(mode_for_s)}"
        rows.append(("mode", mode + lasted))
    if not metrics:
        rows.append(("episode", "- (no /skipvla/metrics yet: none since the arbiter started, or none arrived)"))
    else:
        m = metrics
        rows.append(("episode", f"{m.get('episode', '?')}: {m.get('task', '')}"))
        result = m.get("result", "")
        if m.get("reason"):
            result += f" ({m['reason']})"
        rows.append(("result", result or "-"))
        rows.append(("wall time", f"{_f(m, 'wall_time_s', unit=' s')}   (planner {_f(m, 'time_planner_s', unit=' s')},"
                                  f" vla {_f(m, 'time_vla_s', unit=' s')}, fault {_f(m, 'time_fault_s', unit=' s')})"))
        rows.append(("VLA queries", f"{m.get('vla_queries', '-')}   (chunks {m.get('vla_chunk_queries', '-')},"
                                    f" features-only {m.get('vla_features_queries', '-')})"))
        rows.append(("planner", f"{m.get('planner_calls', '-')} calls, {m.get('planner_fallbacks', '-')} fell back"
                                " to the VLA"))
        rows.append(("planner share", _f(m, "planner_share", "{:.2f}")))
        switch = m.get("last_switch", "")
        if switch:
            what, _, why = switch.partition(": ")
            switch = f"{what}  ({why})" if why else what
        rows.append(("last switch", (switch or "-") + f"   [{m.get('switches', '0')} planner<->vla switches]"))
        if m.get("faults") not in (None, "", "0"):
            rows.append(("faults", f"{m['faults']} ({m.get('recoveries', '0')} recovered), last: "
                                   f"{m.get('last_fault', '') or '-'}"))
        if metrics_age_s is not None:
            rows.append(("metrics age", _age(metrics_age_s)))
    width = max(len(k) for k, _ in rows)
    return "\n".join([head, *(f"{k.ljust(width)}  {v}" for k, v in rows)])


# ---------------------------------------------------------------------------------------------------------
# ROS side
# ---------------------------------------------------------------------------------------------------------
def message_class(type_name: str):
    """``pkg/msg/Type`` (or ``pkg/Type``, ``pkg.msg.Type``) -> the Python message class."""
    parts = re.split(r"[/.]", type_name.strip())
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or not all(parts):
        raise ValueError(f"message type {type_name!r}: expected pkg/msg/Type")
    try:
        return getattr(importlib.import_module(f"{parts[0]}.{parts[1]}"), parts[2])
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"message type {type_name!r} not found in this install: {exc}") from None


def compatible_qos(publisher_qos: list):
    """A subscription QoS that matches every publisher (their QoS profiles): transient local only when all
    of them are (a volatile subscription matches both, a transient local one does not match a volatile
    publisher), reliable only when all are (best effort matches both). None known: best effort, volatile."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    all_latched = bool(publisher_qos) and all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in publisher_qos)
    all_reliable = bool(publisher_qos) and all(q.reliability == ReliabilityPolicy.RELIABLE for q in publisher_qos)
    depth = max([10] + [q.depth for q in publisher_qos if q.history == HistoryPolicy.KEEP_LAST and q.depth])
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE if all_reliable else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if all_latched else DurabilityPolicy.VOLATILE)


def _topic_types(node, topic: str) -> list[str]:
    for name, types in node.get_topic_names_and_types():
        if name == topic:
            return list(types)
    return []


def add_echo_arguments(parser) -> None:
    parser.add_argument("topic", help="topic name, e.g. /skipvla/mode")
    parser.add_argument("--once", action="store_true", help="print the first message and exit")
    parser.add_argument("--count", type=int, default=None, help="exit after this many messages")
    parser.add_argument("--timeout", type=float, default=10.0,
                        help="seconds to wait for the topic and its publisher and, with --once/--count, for the"
                             " messages too (exit 1 when they do not come in that time)")
    parser.add_argument("--type", default=None, help="message type pkg/msg/Type (default: from the ROS graph)")
    parser.add_argument("--qos", default=None, choices=("sensor", "state", "latched", "events"),
                        help="a QoS profile of skipvla_ros.topics (default: compatible with the publishers)")
    parser.add_argument("--full", action="store_true", help="print long arrays in full")
    parser.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: the caller's, else 0)")


def run_echo(args) -> int:
    from skipvla_ros import topics
    from skipvla_ros.client import RosClient

    from rclpy.exceptions import InvalidTopicNameException
    from rclpy.validate_full_topic_name import validate_full_topic_name

    topic = args.topic if args.topic.startswith("/") else "/" + args.topic
    try:
        validate_full_topic_name(topic)
    except InvalidTopicNameException as exc:
        print(f"skipvla echo: {exc}", file=sys.stderr)
        return 2
    wanted = 1 if args.once else args.count
    if wanted is not None and wanted < 1:
        print("skipvla echo: --count must be at least 1", file=sys.stderr)
        return 2
    msg_type = None
    if args.type:
        try:
            msg_type = message_class(args.type)
        except ValueError as exc:
            print(f"skipvla echo: {exc}", file=sys.stderr)
            return 2
    domain_id = rosenv.caller_domain_id(args.domain_id)
    ros = RosClient(domain_id, name="skipvla_echo")
    dropped = [0]
    try:
        deadline = time.monotonic() + args.timeout
        # The type from the graph and the publishers (for the QoS): wait until the topic has a publisher.
        while True:
            types = _topic_types(ros.node, topic)
            publishers = ros.node.get_publishers_info_by_topic(topic)
            known = msg_type is not None or bool(types)
            if known and (publishers or args.qos):
                break
            if time.monotonic() > deadline:
                if not known:
                    print(f"skipvla echo: topic {topic} not found in ROS_DOMAIN_ID={domain_id} within"
                          f" {args.timeout:.0f} s (set ROS_DOMAIN_ID to the graph's, or give --type)",
                          file=sys.stderr)
                    return 1
                break  # no publisher yet: subscribe anyway (best effort, volatile: matches any publisher)
            time.sleep(0.05)
        given = args.type and f"{msg_type.__module__.split('.')[0]}/msg/{msg_type.__name__}"
        if given and types and given not in types:
            print(f"skipvla echo: {topic} is {', '.join(types)} in the graph, not --type {args.type}", file=sys.stderr)
            return 2
        if msg_type is None:
            if len(types) > 1:
                print(f"skipvla echo: {topic} has several types {types}: pick one with --type", file=sys.stderr)
                return 1
            try:
                msg_type = message_class(types[0])
            except ValueError as exc:
                print(f"skipvla echo: {exc}", file=sys.stderr)
                return 1
        qos = topics.qos(args.qos) if args.qos else compatible_qos([p.qos_profile for p in publishers])
        # Bounded: a terminal slower than the topic (--full on images) drops messages, counted, as a DDS queue
        # would, instead of growing without end.
        received: queue.Queue = queue.Queue(maxsize=100)

        def keep(msg) -> None:
            try:
                received.put_nowait(msg)
            except queue.Full:
                dropped[0] += 1

        ros.node.create_subscription(msg_type, topic, keep, qos)
        printed = 0
        while wanted is None or printed < wanted:
            try:
                # Live: wait in short steps, so that Ctrl-C is seen at once.
                msg = received.get(timeout=0.2 if wanted is None else max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                if wanted is None:
                    continue
                why = "" if publishers else f" (no publisher in ROS_DOMAIN_ID={domain_id})"
                print(f"skipvla echo: {printed} of {wanted} message(s) on {topic} within {args.timeout:.0f} s{why}",
                      file=sys.stderr)
                return 1
            print(format_message(msg, full=args.full) + "\n---", flush=True)
            printed += 1
        return 0
    except KeyboardInterrupt:
        return 0
    finally:
        ros.close()
        if dropped[0]:
            print(f"skipvla echo: {dropped[0]} message(s) dropped: the terminal was slower than {topic}",
                  file=sys.stderr)


def add_status_arguments(parser) -> None:
    parser.add_argument("--once", action="store_true",
                        help="print one snapshot and exit (1 when nothing arrived within --timeout)")
    parser.add_argument("--timeout", type=float, default=5.0,
                        help="seconds to wait for /skipvla/mode and /skipvla/metrics: --once exits 1 when neither"
                             " came; live, the screen says so")
    parser.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: the caller's, else 0)")


class _StatusView:
    """What the status screen shows, fed by the two subscriptions' callbacks."""

    def __init__(self):
        self.lock = threading.Lock()
        self.start = time.monotonic()
        self.mode: str | None = None
        self.mode_since = 0.0
        self.mode_from_first = False
        self.metrics: dict | None = None
        self.metrics_at = 0.0
        self.version = 0

    def on_mode(self, msg) -> None:
        with self.lock:
            now = time.monotonic()
            if msg.data != self.mode:
                self.mode_from_first = self.mode is None
                self.mode, self.mode_since = msg.data, now
            self.version += 1

    def on_metrics(self, msg) -> None:
        for status in msg.status:
            if status.name == EPISODE_STATUS:
                with self.lock:
                    self.metrics = {kv.key: kv.value for kv in status.values}
                    self.metrics_at = time.monotonic()
                    self.version += 1
                return

    def render(self, domain_id: int) -> str:
        with self.lock:
            now = time.monotonic()
            return format_status(self.mode, now - self.mode_since if self.mode is not None else None,
                                 self.mode_from_first, self.metrics,
                                 now - self.metrics_at if self.metrics is not None else None,
                                 domain_id, time.strftime("%H:%M:%S"))


def run_status(args) -> int:
    from diagnostic_msgs.msg import DiagnosticArray
    from std_msgs.msg import String

    from skipvla_ros import topics
    from skipvla_ros.client import RosClient

    domain_id = rosenv.caller_domain_id(args.domain_id)
    view = _StatusView()
    ros = RosClient(domain_id, name="skipvla_status")
    try:
        ros.node.create_subscription(String, topics.MODE, view.on_mode, topics.qos("latched"))
        ros.node.create_subscription(DiagnosticArray, topics.METRICS, view.on_metrics, topics.qos("events"))
        view.start = time.monotonic()
        nothing = (f"skipvla status: nothing on {topics.MODE} or {topics.METRICS} in ROS_DOMAIN_ID={domain_id}"
                   f" within {args.timeout:.0f} s: is the arbiter running, and is ROS_DOMAIN_ID the graph's"
                   " (skipvla run prints it)?")
        if args.once:
            deadline = time.monotonic() + args.timeout
            while time.monotonic() < deadline:
                with view.lock:
                    if view.mode is not None and view.metrics is not None:
                        break
                time.sleep(0.05)
            with view.lock:
                got = view.mode is not None or view.metrics is not None
            if not got:
                print(nothing, file=sys.stderr)
                return 1
            print(view.render(domain_id), flush=True)
            return 0
        tty = sys.stdout.isatty()
        shown = -1
        warned = False
        while True:
            with view.lock:
                version = view.version
            silent = version == 0 and time.monotonic() - view.start > args.timeout
            if silent and not warned and not tty:
                print(nothing, file=sys.stderr, flush=True)
                warned = True
            if tty:  # the note on the screen itself: stderr would be cleared away at the next refresh
                note = "\n\n" + nothing.removeprefix("skipvla status: ") if silent else ""
                sys.stdout.write(_CLEAR + view.render(domain_id) + note + "\n\n(Ctrl-C to quit)\n")
                sys.stdout.flush()
            elif version != shown and version > 0:
                print(view.render(domain_id) + "\n", flush=True)
            shown = version
            time.sleep(REFRESH_S)
    except KeyboardInterrupt:
        return 0
    finally:
        ros.close()


# The two commands of skipvla_ros.cli's registry ("skipvla_ros.monitor:echo", "skipvla_ros.monitor:status").
echo = SimpleNamespace(add_arguments=add_echo_arguments, run_cli=run_echo)
status = SimpleNamespace(add_arguments=add_status_arguments, run_cli=run_status)
