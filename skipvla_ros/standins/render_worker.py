"""Camera rendering of the PyBullet stand-in in a separate process.

PyBullet's TinyRenderer holds the GIL for the whole frame (about 65 ms at 320x240 here), which would stall
the physics thread of ``sim_arm``. The worker keeps a mirror :class:`YamSim` of the same scene, applies a
snapshot of the physics state, renders, and sends the images back through a pipe.
"""

from __future__ import annotations

import multiprocessing as mp
import signal


def _serve(conn, sim_kwargs: dict) -> None:
    from skipvla_ros.runner import die_with_parent
    from skipvla_ros.standins.yam_sim import YamSim

    die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the node closes the worker on its own shutdown
    sim = YamSim(**sim_kwargs)
    while True:
        try:
            request = conn.recv()
        except EOFError:
            return
        if request is None:
            return
        snapshot, (ws_w, ws_h), (wr_w, wr_h) = request
        sim.apply_snapshot(snapshot)
        rgb, depth = sim.render_workspace(ws_w, ws_h)
        wrist = sim.render_wrist(wr_w, wr_h)
        conn.send({"workspace_rgb": rgb, "workspace_depth": depth, "wrist_rgb": wrist,
                   "workspace_intrinsics": sim.intrinsics(ws_w, ws_h),
                   "wrist_intrinsics": sim.intrinsics(wr_w, wr_h, wrist=True)})


class RenderWorker:
    def __init__(self, **sim_kwargs):
        ctx = mp.get_context("spawn")  # never fork a process that has started DDS threads
        self.conn, child = ctx.Pipe()
        self.process = ctx.Process(target=_serve, args=(child, sim_kwargs), name="sim_arm_render", daemon=True)
        self.process.start()
        child.close()

    def render(self, snapshot: dict, workspace_size: tuple[int, int], wrist_size: tuple[int, int]) -> dict:
        self.conn.send((snapshot, workspace_size, wrist_size))
        return self.conn.recv()

    def close(self) -> None:
        try:
            self.conn.send(None)
        except (BrokenPipeError, OSError):
            pass
        self.process.join(timeout=2.0)
        if self.process.is_alive():
            self.process.kill()
