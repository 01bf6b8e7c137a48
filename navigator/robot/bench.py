"""`navigator bench robot`: serial-link numbers against the simulated controller.

Compares character-counting streaming (ours) with send-response (one line in flight, the
method GRBL requires for settings writes and the simplest senders use), and times '?'.
"""

from __future__ import annotations

import statistics
import time

from navigator.robot.base import AxisPositions
from navigator.robot.config import load_config
from navigator.robot.driver import GrblHalRobot
from navigator.robot.simulator import SimulatedController


def _rig(speedup: float, rx_buffer: int):
    cfg = load_config().with_(status_poll_s=0.05, status_stale_s=2.0, idle_margin_s=30.0)
    sim = SimulatedController(cfg, speedup=speedup, rx_buffer=rx_buffer)
    robot = GrblHalRobot(cfg, sim.start(), simulator=sim)
    robot.connect()
    return robot, sim


def _stream(robot: GrblHalRobot, moves: int, tag: str, send_response: bool) -> float:
    t0 = time.perf_counter()
    for i in range(1, moves + 1):
        robot.move(AxisPositions(guidewire_insertion_mm=0.01 * (i % 100),
                                 guidewire_rotation_deg=0.1 * (i % 100)), f"{tag}{i}")
        if send_response:
            robot.wait_acked(10.0)
    robot.wait_acked(60.0)
    return time.perf_counter() - t0


def run_bench(moves: int = 200, speedup: float = 1000.0, rx_buffer: int = 1024) -> list[str]:
    """Lines of text with the measured numbers and the comparison."""
    out = [f"robot link bench: {moves} short moves, simulator speedup {speedup:g}, "
           f"RX buffer {rx_buffer} bytes, pty link"]
    robot, sim = _rig(speedup, rx_buffer)
    try:
        rtt = []
        for _ in range(50):
            t = time.perf_counter()
            robot._fresh_status(1.0)
            rtt.append((time.perf_counter() - t) * 1e3)
        out.append(f"status(): a report newer than the call after median "
                   f"{statistics.median(rtt):.2f} ms, max {max(rtt):.2f} ms (background poll "
                   f"every {robot.config.status_poll_s * 1e3:.0f} ms also answers)")
        t_cc = _stream(robot, moves, "cc", send_response=False)
        robot.wait_idle(60.0)
        t_sr = _stream(robot, moves, "sr", send_response=True)
        robot.wait_idle(60.0)
        out.append(f"character counting : {moves / t_cc:8.0f} lines/s ({t_cc * 1e3:.0f} ms to "
                   f"the last ok)")
        out.append(f"send-response      : {moves / t_sr:8.0f} lines/s ({t_sr * 1e3:.0f} ms)")
        out.append(f"ratio              : {t_sr / t_cc:8.2f}x faster with character counting; "
                   f"RX overflows {sim.rx_overflows}")
    finally:
        robot.close()
    return out
