"""An in-process ROS client for tools, benchmarks and tests: a private rclpy context in one domain, one
node spun by a background thread, and small helpers to subscribe, wait for messages, publish and call
services. It is how a test observes "what crosses the wire".

    with RosClient(graph.domain_id) as ros:
        states = ros.subscribe("/joint_states", JointState)
        msg = states.wait(lambda m: len(m.name) == 7, timeout=5)
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any, Callable

from skipvla_ros import rosenv, topics


class Inbox:
    """Messages of one subscription with their receipt time (``time.monotonic()``)."""

    def __init__(self, maxlen: int = 10_000):
        self.items: deque[tuple[float, Any]] = deque(maxlen=maxlen)
        self.cond = threading.Condition()
        self.count = 0

    def _put(self, msg) -> None:
        with self.cond:
            self.items.append((time.monotonic(), msg))
            self.count += 1
            self.cond.notify_all()

    @property
    def messages(self) -> list:
        with self.cond:
            return [m for _, m in self.items]

    @property
    def stamped(self) -> list[tuple[float, object]]:
        """(receipt time, message) pairs, oldest first."""
        with self.cond:
            return list(self.items)

    def last(self):
        with self.cond:
            return self.items[-1][1] if self.items else None

    def clear(self) -> None:
        with self.cond:
            self.items.clear()

    def wait(self, predicate: Callable[[Any], bool] | None = None, timeout: float = 10.0, new: bool = False):
        """The first message (after now, if ``new``) for which ``predicate`` holds; TimeoutError if none."""
        deadline = time.monotonic() + timeout
        with self.cond:
            start = self.count if new else self.count - len(self.items)
            while True:
                seen = self.count - len(self.items)
                for k, (_, msg) in enumerate(self.items):
                    if seen + k >= start and (predicate is None or predicate(msg)):
                        return msg
                start = max(start, self.count)
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(f"no matching message within {timeout:.1f} s")
                self.cond.wait(remaining)


class RosClient:
    def __init__(self, domain_id: int, name: str = "skipvla_client"):
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        rosenv.prepare_client(domain_id)
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, name=f"{name}_spin", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        from rclpy.executors import ExternalShutdownException

        try:
            while self.context.ok() and not self._stop.is_set():
                self.executor.spin_once(timeout_sec=0.05)
        except (ExternalShutdownException, Exception):  # shutting down
            pass

    def subscribe(self, topic: str, msg_type, qos: str = "state", maxlen: int = 10_000) -> Inbox:
        inbox = Inbox(maxlen)
        self.node.create_subscription(msg_type, topic, inbox._put, topics.qos(qos))
        return inbox

    def publisher(self, topic: str, msg_type, qos: str = "state"):
        return self.node.create_publisher(msg_type, topic, topics.qos(qos))

    def wait_for_subscribers(self, publisher, count: int = 1, timeout: float = 10.0, nodes=()) -> None:
        """Until ``publisher`` has matched ``count`` subscriptions and a subscription of each node named in
        ``nodes``, its own or a helper node's (named ``<node>_...``, as the arbiter's e-stop node); a reliable,
        transient local message still reaches a late one, but late."""
        deadline = time.monotonic() + timeout
        while True:
            found = [info.node_name for info in self.node.get_subscriptions_info_by_topic(publisher.topic_name)]
            missing = sorted(n for n in set(nodes) if not any(f == n or f.startswith(n + "_") for f in found))
            if not missing and publisher.get_subscription_count() >= max(count, len(set(nodes))):
                return
            if time.monotonic() > deadline:
                raise TimeoutError(f"no subscriber on {publisher.topic_name} within {timeout:.0f} s"
                                   + (f" from {missing}" if missing else ""))
            time.sleep(0.05)

    def call(self, service: str, srv_type, request=None, timeout: float = 10.0):
        client = self.node.create_client(srv_type, service)
        try:
            if not client.wait_for_service(timeout_sec=timeout):
                raise TimeoutError(f"service {service} not available within {timeout:.0f} s")
            future = client.call_async(request if request is not None else srv_type.Request())
            deadline = time.monotonic() + timeout
            while not future.done():
                if time.monotonic() > deadline:
                    raise TimeoutError(f"service {service} did not answer within {timeout:.0f} s")
                time.sleep(0.01)
            return future.result()
        finally:
            self.node.destroy_client(client)

    def now(self):
        return self.node.get_clock().now()

    def close(self) -> None:
        """Gone from the graph when this returns: the node is destroyed before the context shuts down (a
        context alone leaves its participant, and a latched publisher's last message, to garbage collection,
        and a node started later would still receive it)."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()

    def __enter__(self) -> "RosClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
