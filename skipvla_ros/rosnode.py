"""The one ``main()`` of every node: init, build the node, spin, and a clean shutdown.

    def main(args=None) -> int:
        return rosnode.run(SimArm, "sim_arm", args)

A node that cannot start for a reason the operator can fix (a bad parameter, a missing checkpoint or
weights file, an SDK that does not come up: ``startup_errors``) says why in one FATAL line and exits 1;
Ctrl-C and SIGTERM are a normal exit (0). The node's ``destroy_node`` does its own clean-up (holding the
arm, closing the SDK, closing a bag). Once the node spins, Ctrl-C stops it between callbacks, never in one.

Every node spins rclpy's EventsExecutor (C++, one thread): with the executors written in Python a 100 Hz
/joint_states subscription that does nothing cost 15 % of a core (SingleThreadedExecutor) or 54 %
(MultiThreadedExecutor, 2 threads), against 5 % here (scratch probes on this 2-core machine), and the idle sim graph
used 1.7 of its 2 cores. A node's slow work (physics, cameras, inference, planning, detection) runs in its own
thread (``start_thread``), so callbacks stay short. rclpy 7.1.6's ``EventsExecutor.spin()`` without a timeout
never dispatches (it busy-waits, deaf to Ctrl-C): it is spun with a timeout instead. Nor can it call a
subscription callback that takes the message info (``callback(msg, info)``: "SystemError: null argument to
internal routine"): the arbiter spins those on a SingleThreadedExecutor of its own."""

from __future__ import annotations

import logging
import signal
import threading
import time
from typing import Callable, Iterator

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor

STARTUP_ERRORS: tuple[type[BaseException], ...] = (ValueError, OSError, RuntimeError)
PACKAGE_LOGGER = "skipvla_ros"


class RclpyHandler(logging.Handler):
    """Python ``logging`` records of the package's plain modules (the core and the stand-ins have no rclpy) to a
    node's rclpy logger: the console and /rosout, with the node's name, in the ROS format."""

    def __init__(self, logger) -> None:
        super().__init__()
        self.logger = logger

    def emit(self, record: logging.LogRecord) -> None:
        try:
            text = f"{record.name.removeprefix(PACKAGE_LOGGER + '.')}: {record.getMessage()}"
            if record.levelno >= logging.ERROR:
                self.logger.error(text)
            elif record.levelno >= logging.WARNING:
                self.logger.warning(text)
            elif record.levelno >= logging.INFO:
                self.logger.info(text)
            else:
                self.logger.debug(text)
        except Exception:
            self.handleError(record)


def log_package_to(logger) -> RclpyHandler:
    """Route the package's ``logging`` records from INFO up to ``logger`` (and no longer to Python's stderr)."""
    handler = RclpyHandler(logger)
    package = logging.getLogger(PACKAGE_LOGGER)
    package.addHandler(handler)
    package.setLevel(logging.INFO)
    package.propagate = False
    return handler


SPIN_TIMEOUT_S = 1.0  # spin_once's longest wait for an event (a shutdown wakes it at once)


def run(factory: Callable[[], rclpy.node.Node], name: str, args=None,
        startup_errors: tuple[type[BaseException], ...] = STARTUP_ERRORS) -> int:
    # rclpy's SIGINT handler shuts the context down (the executor then stops after the callback it is in) and
    # calls the Python handler too, whose default raises KeyboardInterrupt wherever the main thread is: inside
    # a callback (seen: the recorder stopped while it opened an episode's bag, which then was never closed).
    # So once the node spins, SIGINT only stops the executor; during the start-up it interrupts as usual.
    spinning = threading.Event()

    def on_sigint(_signum, _frame) -> None:
        if not spinning.is_set():
            raise KeyboardInterrupt

    signal.signal(signal.SIGINT, on_sigint)   # before rclpy.init, whose handler calls it after its own
    rclpy.init(args=args)
    node = executor = None
    try:
        try:
            node = factory()
        except startup_errors as exc:
            rclpy.logging.get_logger(name).fatal(f"cannot start: {exc}")
            return 1
        log_package_to(node.get_logger())
        executor = EventsExecutor()
        executor.add_node(node)
        spinning.set()
        while rclpy.ok():
            executor.spin_once(timeout_sec=SPIN_TIMEOUT_S)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if rclpy.ok():
            raise
        # Ctrl-C / SIGTERM shut the context down under a spinning executor: rclpy then raises an RCLError
        # ("the given context is not valid") from the wait set instead of ExternalShutdownException.
    finally:
        if executor is not None:
            executor.shutdown()  # joins its timer thread: left running, the process aborts on exit
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


def every(period: float, running: Callable[[], bool], wake: threading.Event | None = None) -> Iterator[None]:
    """A node thread's schedule: yields once every ``period`` s (perf_counter) while ``running()``; a pass that
    takes longer than the period starts the next at once, not a burst of the missed ones. ``wake``, once set,
    yields at once (and is cleared): an extra pass, the others kept to their times (one it runs past is not
    made up: the woken pass stands in for it)."""
    next_at = time.perf_counter()
    while running():
        yield
        now = time.perf_counter()
        if now >= next_at:                  # the scheduled pass (a woken one leaves the schedule as it is)
            next_at = max(next_at + period, now)
        delay = next_at - time.perf_counter()
        if delay > 0:
            if wake is None:
                time.sleep(delay)
            elif wake.wait(delay):
                wake.clear()


def start_thread(target: Callable[[], None], name: str) -> threading.Thread:
    """A node's own loop in a daemon thread (physics, cameras, inference, a driver's control loop). An error
    it raises once the context is shut down (Ctrl-C while it publishes: "publisher's context is invalid")
    ends it quietly; any other error goes to Python's thread excepthook as usual."""
    def run() -> None:
        try:
            target()
        except Exception:
            if rclpy.ok():
                raise

    thread = threading.Thread(target=run, name=name, daemon=True)
    thread.start()
    return thread
