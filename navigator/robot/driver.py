"""The grblHAL serial driver: one class for real hardware and the simulated controller.

Threads: a reader (every line from the controller is classified and matched) and a poller
('?' every status_poll_s, watchdogs for stale status and missing acks). Any fault (lost link,
timeout, alarm, refused move, garbled reply, unexpected reset or position) sends a feed hold,
is latched, and every further motion is refused until `recover()`.
"""

from __future__ import annotations

import functools
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import serial

from navigator.errors import InputError, RobotError
from navigator.robot import protocol as P
from navigator.robot.base import AXES, AxisPositions, Event, MotionRefused, Robot, RobotStatus
from navigator.robot.config import RobotConfig


@dataclass
class _Pending:
    line: str
    nbytes: int
    kind: str  # motion | command | sync
    move_id: str | None
    sent_at: float
    done: threading.Event = field(default_factory=threading.Event)
    result: str | None = None  # "ok" | "error" | "flushed"
    code: int | None = None
    output: list[str] = field(default_factory=list)


def plan_gcode(config: RobotConfig, start: AxisPositions, target: AxisPositions,
               line_number: int | None = None) -> tuple[str | None, float]:
    """(G-code line or None if nothing moves, duration in s) for a straight move.

    Feed per move so that every axis stays within its own max rate (protocol.feed_for_move);
    `feed_mode = "inverse_time"` sends G93 with F = 1 / duration instead.
    """
    dec = config.decimals
    delta, targets, rates = {}, {}, {}
    for ax in sorted(config.axes, key=lambda a: "XYZABCUVW".index(a.letter)):
        t = round(getattr(target, ax.name), dec)
        d = t - round(getattr(start, ax.name), dec)
        targets[ax.letter] = t
        if abs(d) > 0.5 * 10 ** -dec:
            delta[ax.letter] = d
            rates[ax.letter] = ax.max_rate_per_min
    if not delta:
        return None, 0.0
    feed, t_min = P.feed_for_move(delta, rates, config.rate_fraction)
    line = P.format_move(targets, feed, line_number=line_number, decimals=dec,
                         inverse_time_min=t_min if config.feed_mode == "inverse_time" else None)
    return line, t_min * 60.0


def _holds_on_interrupt(fn):
    """Ctrl-C inside a driver call: feed hold first, then let the interrupt through."""

    @functools.wraps(fn)
    def wrapper(self, *a, **kw):
        try:
            return fn(self, *a, **kw)
        except KeyboardInterrupt:
            self._interrupt_hold()
            raise

    return wrapper


class GrblHalRobot(Robot):
    """Driver for a grblHAL (or GRBL 1.1) controller at `port` (path or pyserial URL)."""

    def __init__(self, config: RobotConfig, port: str, *, simulator=None):
        self.config = config
        self.port = port
        self.simulator = simulator
        self._ser = None
        self._lock = threading.RLock()
        self._cv = threading.Condition(self._lock)
        self._wlock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._pending: deque[_Pending] = deque()
        self._sent: dict[str, str] = {}  # move_id -> line, for the life of this object
        self._inflight: list[str] = []  # moves not yet confirmed complete
        self.unconfirmed: list[str] = []  # moves whose ok never came (flushed or lost)
        self.refused: list[str] = []  # moves the controller answered with error:N
        self._line_no = 0
        self._fault: str | None = None
        self._events: list[Event] = []
        self._status: P.StatusReport | None = None
        self._status_t = 0.0
        self._wco: tuple[float, ...] | None = None
        self._banner_seq = 0
        self._expect_banner = False
        self._connected = False
        self._link_lost = False  # set by _lost_link, cleared by connect()
        self._alarm: int | None = None
        self._target: AxisPositions | None = None
        self._index: dict[str, int] = {}
        self._rx_size = config.rx_buffer_bytes
        self._planner_blocks: int | None = None
        self.build_info = P.BuildInfo()
        self.controller_settings: dict[int, str] = {}
        self.warnings: list[str] = []
        self.garbled_status = 0
        self.last_move_s = 0.0

    # ------------------------------------------------------------------ connection
    @_holds_on_interrupt
    def connect(self) -> None:
        """Open, soft reset, banner, `$I` axes check, `$$` comparison, first status."""
        cfg = self.config
        if self._ser is not None:
            self._shutdown(stop_simulator=False)
        try:
            self._ser = serial.serial_for_url(self.port, baudrate=cfg.baud, timeout=0.05,
                                              write_timeout=2.0)
        except (serial.SerialException, OSError, ValueError) as err:
            raise RobotError(f"cannot open robot port {self.port!r}: {err}. Check the cable "
                             "and --port (serial:PORT, sim or none)") from None
        self._stop.clear()
        self._link_lost = False
        self._drain_input(0.1)  # a banner printed before we opened is stale
        self._start_thread(self._reader, "robot-reader")
        try:
            self._soft_reset_wait()
            info = P.parse_build_info(self._command("$I"))
            self.build_info = info
            if info.rx_buffer:
                self._rx_size = min(cfg.rx_buffer_bytes, info.rx_buffer)
            self._planner_blocks = info.planner_blocks
            letters = info.axes or "XYZ"  # GRBL 1.1 without [AXS:] drives X, Y, Z
            missing = [f"{a.name} ({a.letter})" for a in cfg.axes if a.letter not in letters]
            if missing:
                raise RobotError(f"controller at {self.port} has axes {letters!r} but the "
                                 f"config {cfg.path} needs {', '.join(missing)}: refusing to "
                                 "connect; fix the axis letters or the controller build")
            self._index = {a.name: letters.index(a.letter) for a in cfg.axes}
            self.controller_settings = P.parse_settings(self._command("$$"))
            self._compare_settings(self.controller_settings)
            self._start_thread(self._poller, "robot-poller")
            st = self._fresh_status(cfg.connect_s)
            if st is None:
                raise RobotError(f"no status report from {self.port} within {cfg.connect_s} s")
            with self._lock:
                self._connected = True
                self._target = self._work_positions(st)
            if st.state == "Alarm":
                code = f" ({P.alarm_text(st.substate)})" if st.substate else ""
                self._warn(f"controller is in Alarm{code}: unlock ($X) or home ($H) first")
        except BaseException:
            self._shutdown(stop_simulator=False)
            raise

    def _compare_settings(self, s: dict[int, str]) -> None:
        def num(k):
            try:
                return float(s[k])
            except (KeyError, ValueError):
                return None

        if num(13) == 1:
            raise RobotError("controller reports in inches ($13=1); positions would be wrong. "
                             "Set $13=0 on the controller, then connect again")
        checks = (("steps_per_unit", 100), ("max_rate_per_min", 110),
                  ("acceleration_per_s2", 120))
        for ax in self.config.axes:
            i = self._index[ax.name]
            for attr, base in checks:
                want, have = getattr(ax, attr), num(base + i)
                if have is None:
                    self._warn(f"controller has no ${base + i} ({attr} of {ax.letter})")
                elif abs(have - want) > 1e-3 * max(1.0, abs(want)):
                    self._warn(f"${base + i}={have:g} on the controller but {attr} = {want:g} "
                               f"for {ax.name} in {self.config.path}")
            travel = num(130 + i)
            if travel is not None and abs(travel - (ax.max - ax.min)) > 1e-3 * max(1, travel):
                self._warn(f"${130 + i}={travel:g} (max travel of {ax.letter}) differs from "
                           f"max - min = {ax.max - ax.min:g} in {self.config.path}")
            rot = num(376)
            if rot is not None and bool(int(rot) >> i & 1) != ax.rotary:
                self._warn(f"$376 rotary mask says {ax.letter} is "
                           f"{'rotary' if int(rot) >> i & 1 else 'linear'}, config says "
                           f"{'rotary' if ax.rotary else 'linear'}")
        if num(20) == 0:
            self._warn("controller soft limits are off ($20=0); only the driver checks travel")

    def _drain_input(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        try:
            while time.monotonic() < end:
                self._ser.read(4096)
        except Exception:  # noqa: BLE001 - a dead port shows up at the reset
            pass

    def close(self, hold_if_moving: bool = True) -> None:
        """Stop the threads and close the port; hold first if the robot is moving."""
        with self._lock:
            moving = self._status is not None and self._status.state in P.MOVING_STATES
        if self._connected and moving and hold_if_moving:
            self._try_write(P.RT_FEED_HOLD)
        self._shutdown()

    def _shutdown(self, stop_simulator: bool = True) -> None:
        self._stop.set()
        self._connected = False
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=1.0)
        self._threads.clear()
        if self._ser is not None:
            try:
                self._ser.close()
            except Exception:  # noqa: BLE001 - closing a dead port
                pass
            self._ser = None
        if stop_simulator and self.simulator is not None:
            self.simulator.stop()
            self.simulator = None

    # ------------------------------------------------------------------ threads
    def _start_thread(self, fn, name: str) -> None:
        t = threading.Thread(target=fn, name=name, daemon=True)
        self._threads.append(t)
        t.start()

    def _reader(self) -> None:
        buf = b""
        ser = self._ser
        while not self._stop.is_set():
            try:
                chunk = ser.read(max(1, ser.in_waiting))
            except Exception as err:  # noqa: BLE001 - pyserial raises several kinds
                if not self._stop.is_set():
                    self._lost_link(f"read failed: {err}")
                return
            if not chunk:
                continue
            buf += chunk
            while b"\n" in buf:
                raw, buf = buf.split(b"\n", 1)
                line = raw.rstrip(b"\r").decode("latin-1")
                if line.strip():
                    self._on_line(line)

    def _poller(self) -> None:
        cfg = self.config
        while not self._stop.wait(cfg.status_poll_s):
            if not self._try_write(P.RT_STATUS):
                return
            now = time.monotonic()
            with self._lock:
                if not self._connected or self._fault or self._expect_banner:
                    continue
                age = now - self._status_t
                if age > cfg.status_stale_s:
                    self._set_fault(f"no status report for {age:.1f} s: link lost or "
                                    "controller stalled")
                    continue
                if self._pending and self._pending[0].kind == "motion":
                    p = self._pending[0]
                    moving = self._status is not None and self._status.state in P.MOVING_STATES
                    if now - p.sent_at > cfg.ack_s and not moving:
                        self._set_fault(f"no ok for move {p.move_id!r} ({p.line}) within "
                                        f"{cfg.ack_s} s")

    # ------------------------------------------------------------------ incoming lines
    def _on_line(self, line: str) -> None:
        r = P.parse_line(line)
        with self._cv:
            if r.kind == "status":
                st = r.status
                self._status, self._status_t = st, time.monotonic()
                if st.wco is not None:
                    self._wco = st.wco
                if (self._connected and not self._fault and not self._pending
                        and not self._inflight and st.state == "Idle"):
                    drift = self._off_target(st)
                    if drift:
                        self._set_fault(f"unexpected position while idle: {drift}")
                if st.state == "Alarm" and self._inflight and not self._fault \
                        and not self._expect_banner:
                    self._set_fault(f"controller entered Alarm"
                                    f"{' ' + P.alarm_text(st.substate) if st.substate else ''}")
            elif r.kind in ("ok", "error"):
                self._on_reply(r, line)
            elif r.kind == "alarm":
                self._alarm = r.code
                self._event("alarm", P.alarm_text(r.code))
                if self._expect_banner and r.code in (3, 6):
                    self._warn(f"{P.alarm_text(r.code)} after our soft reset")
                elif self._connected or self._pending:
                    self._set_fault(f"controller raised {P.alarm_text(r.code)}")
            elif r.kind == "message":
                self._event("message", r.text)
                if self._pending and self._pending[0].kind == "command":
                    self._pending[0].output.append(line)
            elif r.kind == "banner":
                self._banner_seq += 1
                self._flush_pending("the controller reset and flushed its buffer")
                if not self._expect_banner and self._connected:
                    self._set_fault(f"controller reset unexpectedly (banner {line.strip()!r}): "
                                    "its queue was flushed and position may be lost")
                self._event("reset", line.strip())
            elif r.kind in ("feedback", "setting", "startup"):
                if self._pending and self._pending[0].kind == "command":
                    self._pending[0].output.append(line)
            else:  # unknown / garbled
                if line.lstrip().startswith("<"):
                    self.garbled_status += 1
                    self._event("warning", f"ignored garbled status report {line!r}")
                elif self._pending:
                    self._set_fault(f"garbled reply {line!r} while waiting for the answer to "
                                    f"{self._pending[0].line!r}: cannot tell if it was accepted")
                else:
                    self._event("warning", f"ignored unrecognised line {line!r}")
            self._cv.notify_all()

    def _on_reply(self, r: P.Response, line: str) -> None:
        if not self._pending:
            self._set_fault(f"unexpected {line.strip()!r} with no line awaiting a reply: the "
                            "stream is out of step")
            return
        p = self._pending.popleft()
        p.result, p.code = r.kind, r.code
        p.done.set()
        if r.kind == "error":
            if p.kind == "motion":
                self.refused.append(p.move_id)
                if p.move_id in self._inflight:
                    self._inflight.remove(p.move_id)
                self._set_fault(f"controller refused move {p.move_id!r} ({p.line}): "
                                f"{P.error_text(r.code)}; it was not executed")
            if p.kind != "sync":
                self._clear_sticky_error()

    def _clear_sticky_error(self) -> None:
        """grblHAL keeps the last error and answers later G-code with it until an empty
        line, a good '$' command or a reset (protocol.c, COMPATIBILITY_LEVEL 0)."""
        p = _Pending("", 1, "sync", None, time.monotonic())
        self._pending.append(p)
        self._try_write(b"\n")

    def _flush_pending(self, why: str) -> None:
        for p in self._pending:
            p.result = "flushed"
            p.done.set()
            if p.kind == "motion":
                self.unconfirmed.append(p.move_id)
        self._pending.clear()

    # ------------------------------------------------------------------ faults, events
    def _event(self, kind: str, message: str) -> None:
        self._events.append(Event(time.time(), kind, message))

    def _warn(self, message: str) -> None:
        self.warnings.append(message)
        self._event("warning", message)

    def _set_fault(self, reason: str) -> None:
        """Latch the first fault, send a feed hold, refuse motion until recover()."""
        with self._cv:
            if self._fault is not None:
                return
            self._fault = reason
            held = self._try_write(P.RT_FEED_HOLD)
            if not held:
                self._fault += " (feed hold could not be sent: the link is down)"
            self._event("fault", self._fault)
            self._cv.notify_all()

    def _lost_link(self, why: str) -> None:
        with self._cv:
            self._link_lost = True
            self._flush_pending("link lost")
            self._set_fault(f"lost link to {self.port}: {why}")

    def _fault_error(self) -> RobotError:
        extra = []
        if self._inflight:
            extra.append(f"moves not confirmed complete: {self._inflight}")
        if self.unconfirmed:
            extra.append(f"moves sent whose ok was never seen (not resent): {self.unconfirmed}")
        if self.refused:
            extra.append(f"moves refused by the controller: {self.refused}")
        more = ("; " + "; ".join(extra)) if extra else ""
        return RobotError(f"robot held: {self._fault}{more}. Motion is refused until recover()")

    def _interrupt_hold(self) -> None:
        self._try_write(P.RT_FEED_HOLD)
        with self._lock:
            if self._fault is None:
                self._fault = "interrupted by the user (Ctrl-C): feed hold sent"
                self._event("fault", self._fault)

    def events(self) -> list[Event]:
        with self._lock:
            out, self._events = self._events, []
        return out

    @property
    def fault(self) -> str | None:
        return self._fault

    @property
    def held(self) -> bool:
        return self._fault is not None

    # ------------------------------------------------------------------ writing
    def _try_write(self, data: bytes) -> bool:
        ser = self._ser
        if ser is None:
            return False
        try:
            with self._wlock:
                ser.write(data)
            return True
        except Exception as err:  # noqa: BLE001
            if not self._stop.is_set() and data != P.RT_FEED_HOLD:
                threading.Thread(target=self._lost_link, args=(f"write failed: {err}",),
                                 daemon=True).start()
            return False

    def _send_line(self, line: str, kind: str, move_id: str | None = None,
                   timeout_s: float | None = None) -> _Pending:
        """Character counting: send when the controller's RX buffer has room for the line."""
        n = len(line) + 1
        if n > min(self.config.max_line_chars, self._rx_size):
            raise MotionRefused(f"line too long for the controller ({n} > "
                                f"{self.config.max_line_chars}): {line!r}")
        deadline = time.monotonic() + (timeout_s or self.config.command_s)
        with self._cv:
            while sum(p.nbytes for p in self._pending) + n > self._rx_size:
                if self._fault and kind == "motion":
                    raise self._fault_error()
                if time.monotonic() > deadline:
                    self._set_fault("controller receive buffer did not drain "
                                    f"within {timeout_s or self.config.command_s} s")
                    raise self._fault_error()
                self._cv.wait(0.05)
            p = _Pending(line, n, kind, move_id, time.monotonic())
            self._pending.append(p)
            if not self._try_write((line + "\n").encode("ascii")):
                self._pending.remove(p)
                self._lost_link("write failed")
                raise self._fault_error()
        return p

    def _command(self, line: str, timeout_s: float | None = None) -> list[str]:
        """Send one non-motion line, wait for its ok; return the lines it produced."""
        t = timeout_s or self.config.command_s
        p = self._send_line(line, "command", timeout_s=t)
        if not p.done.wait(t):
            self._set_fault(f"no reply to {line!r} within {t} s")
            raise self._fault_error()
        if p.result == "error":
            raise RobotError(f"controller answered {line!r} with {P.error_text(p.code)}")
        if p.result == "flushed":
            raise RobotError(f"{line!r} was flushed: {self._fault or 'controller reset'}")
        return p.output

    def _soft_reset_wait(self) -> None:
        """0x18, then wait for the banner (the external simulator prints one before we
        listen, so a reset is always sent first)."""
        with self._cv:
            self._expect_banner = True
            seq = self._banner_seq
        try:
            self._try_write(P.RT_SOFT_RESET)
            deadline = time.monotonic() + self.config.connect_s
            with self._cv:
                while self._banner_seq == seq:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        raise RobotError(f"no GRBL/grblHAL banner from {self.port} within "
                                         f"{self.config.connect_s} s after a soft reset: wrong "
                                         "port or baud rate, or the controller is not running")
                    self._cv.wait(min(left, 0.05))
                self._flush_pending("soft reset")
        finally:
            time.sleep(0.02)  # let the lines after the banner ([MSG:...]) arrive first
            with self._cv:
                self._expect_banner = False

    # ------------------------------------------------------------------ status
    def _fresh_status(self, timeout_s: float) -> P.StatusReport | None:
        """Ask '?' (again every 0.25 s: a '?' may go unanswered) until a new report comes."""
        t0 = asked = time.monotonic()
        self._try_write(P.RT_STATUS)
        with self._cv:
            while self._status_t <= t0:
                now = time.monotonic()
                if now >= t0 + timeout_s:
                    return None
                if now - asked > 0.25:
                    asked = now
                    self._try_write(P.RT_STATUS)
                self._cv.wait(min(t0 + timeout_s - now, 0.05))
            return self._status

    def _machine(self, st: P.StatusReport) -> AxisPositions:
        m = st.machine(self._wco)
        if m is None:
            m = st.wpos or ()
        return AxisPositions(**{n: (m[i] if i < len(m) else math.nan)
                                for n, i in self._index.items()})

    def _work_positions(self, st: P.StatusReport) -> AxisPositions:
        m = self._machine(st)
        w = self._wco
        return AxisPositions(**{n: getattr(m, n) - (w[i] if w and i < len(w) else 0.0)
                                for n, i in self._index.items()})

    def status(self) -> RobotStatus:
        """A fresh status when the controller answers soon, else the last one (see age_s)."""
        st = self._fresh_status(max(3 * self.config.status_poll_s, 0.3)) if self._connected \
            else None
        with self._lock:
            st = st or self._status
            if st is None:
                zero = AxisPositions()
                return RobotStatus("Unknown", zero, zero, held=self.held, fault=self._fault,
                                   age_s=math.inf)
            return RobotStatus(
                state=st.state, substate=st.substate, positions=self._work_positions(st),
                machine=self._machine(st), feed=st.feed, buffer_blocks=st.buffer_blocks,
                buffer_bytes=st.buffer_bytes, line_number=st.line_number, pins=st.pins,
                alarm=st.substate if st.state == "Alarm" else None, held=self.held,
                fault=self._fault, age_s=time.monotonic() - self._status_t,
                fields=dict(st.fields))

    # ------------------------------------------------------------------ motion
    def _check_target(self, target: AxisPositions, start: AxisPositions, *,
                      step_check: bool = True) -> None:
        for ax in self.config.axes:
            v = getattr(target, ax.name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise InputError(f"{ax.name} target {v!r} is not a finite number")
            i = self._index.get(ax.name, 0)
            wco = self._wco[i] if self._wco and i < len(self._wco) else 0.0
            m = v + wco
            if not ax.min - 1e-9 <= m <= ax.max + 1e-9:
                raise MotionRefused(f"{ax.name} target {v:g} {ax.unit} (machine {m:g}) is outside "
                                    f"the travel [{ax.min:g}, {ax.max:g}] of "
                                    f"{self.config.path}; nothing was sent")
            d = v - getattr(start, ax.name)
            if step_check and abs(d) > ax.max_step + 1e-9:
                raise MotionRefused(f"{ax.name} step of {d:g} {ax.unit} exceeds max_step "
                                    f"{ax.max_step:g} in {self.config.path}; nothing was sent")

    def _refuse_if_unsafe(self) -> None:
        if self._fault:
            raise MotionRefused(f"motion refused: {self._fault_error()}")
        if not self._connected:
            raise MotionRefused("motion refused: the robot is not connected (call connect())")
        st = self._status
        if st is not None and st.state in ("Alarm", "Sleep", "Door", "Check"):
            raise MotionRefused(f"motion refused: controller is in {st.state}"
                                f"{':' + str(st.substate) if st.substate is not None else ''}; "
                                "unlock or home first")

    @_holds_on_interrupt
    def move(self, target: AxisPositions, move_id: str) -> None:
        """Queue one move to absolute `target` (work coordinates, mm/deg). Sent once only:
        a move id seen before is refused, whatever happened to it."""
        if not isinstance(target, AxisPositions):
            raise InputError(f"move target must be AxisPositions, got {type(target).__name__}")
        with self._lock:
            self._refuse_if_unsafe()
            if move_id in self._sent:
                raise MotionRefused(f"move {move_id!r} was already sent once "
                                    f"({self._sent[move_id]!r}); the driver never resends a "
                                    "motion. Check the position and use a new id")
            start = self._target or self._work_positions(self._status)
            self._check_target(target, start)
            line, dur = plan_gcode(self.config, start, target, self._line_no + 1)
            self._sent[move_id] = line or "(no motion)"
            if line is None:
                return
            self._line_no += 1
            self._inflight.append(move_id)
            self._target = target
            self.last_move_s = dur
        self._send_line(line, "motion", move_id, timeout_s=self.config.ack_s)

    @_holds_on_interrupt
    def wait_idle(self, timeout_s: float) -> RobotStatus:
        """Wait for every ack and an Idle report with an empty planner; check the position."""
        deadline = time.monotonic() + timeout_s
        acked_at = None
        off_target = 0
        with self._cv:
            while True:
                if self._fault:
                    raise self._fault_error()
                now = time.monotonic()
                if not self._pending and acked_at is None:
                    acked_at = now
                st = self._status
                if acked_at is not None and st is not None and self._status_t > acked_at:
                    planner_empty = (st.buffer_blocks is None or self._planner_blocks is None
                                     or st.buffer_blocks >= self._planner_blocks)
                    if st.state == "Idle" and planner_empty:
                        bad = self._off_target(st)
                        if not bad:
                            break
                        off_target += 1
                        if off_target >= 3:
                            self._set_fault(f"unexpected position: {bad}")
                            raise self._fault_error()
                        acked_at = self._status_t
                if now > deadline:
                    self._set_fault(f"robot not idle within {timeout_s:.1f} s (state "
                                    f"{st.state if st else 'unknown'})")
                    raise self._fault_error()
                self._cv.wait(0.05)
            self._inflight.clear()
        return self.status()

    def wait_acked(self, timeout_s: float) -> None:
        """Wait until every line sent so far has its ok (send-response streaming)."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while self._pending:
                if self._fault:
                    raise self._fault_error()
                if time.monotonic() > deadline:
                    self._set_fault(f"no ok within {timeout_s} s for {self._pending[0].line!r}")
                    raise self._fault_error()
                self._cv.wait(0.05)

    def _off_target(self, st: P.StatusReport) -> str:
        if self._target is None:
            return ""
        pos = self._work_positions(st)
        bad = []
        for ax in self.config.axes:
            want, have = getattr(self._target, ax.name), getattr(pos, ax.name)
            if not abs(want - have) <= self.config.tolerance(ax.name):
                bad.append(f"{ax.name} is {have:.3f} {ax.unit}, expected {want:.3f}")
        return "; ".join(bad)

    def hold(self) -> None:
        """Feed hold ('!'): decelerate and stop; `resume()` continues."""
        if not self._try_write(P.RT_FEED_HOLD):
            raise RobotError(f"could not send feed hold to {self.port}: link down")
        self._event("info", "feed hold sent")

    def resume(self) -> None:
        """Cycle start ('~') after a user hold. Refused while a fault is latched."""
        if self._fault:
            raise MotionRefused(f"resume refused: {self._fault}. A latched fault is cleared "
                                "by recover() (soft reset), never by resuming")
        if not self._try_write(P.RT_CYCLE_START):
            raise RobotError(f"could not send resume to {self.port}: link down")

    def reset(self) -> None:
        """Soft reset (0x18): stop at once, flush the controller's queue (not a recovery)."""
        with self._lock:
            self._flush_pending("soft reset")
            self._target = None
        self._soft_reset_wait()
        st = self._fresh_status(self.config.connect_s)
        with self._lock:
            self._target = self._work_positions(st) if st else None

    def recover(self, unlock: bool = True) -> RobotStatus:
        """Soft reset, unlock an alarm ($X), resync the position and clear the fault."""
        reader_alive = any(t.name == "robot-reader" and t.is_alive() for t in self._threads)
        if self._ser is None or self._link_lost or not reader_alive:
            raise RobotError(f"cannot recover: the link to {self.port} is down; close() and "
                             "connect() again (the fault stays latched), then recover()")
        with self._lock:
            self._flush_pending("recover")
            self._target = None
        self._soft_reset_wait()
        st = self._fresh_status(self.config.connect_s)
        if st is None:
            raise RobotError(f"recover failed: no status from {self.port} after a soft reset")
        if st.state == "Alarm" and unlock:
            self._command("$X")
            self._warn("alarm unlocked by recover(); re-home if the position may be lost")
            st = self._fresh_status(self.config.connect_s) or st
        with self._lock:
            self._event("info", f"recovered from: {self._fault}")
            self._fault = None
            self._inflight.clear()
            self._target = self._work_positions(st)
        return self.status()

    def unlock(self) -> None:
        self._command("$X")
        with self._lock:
            if self._status is not None:
                self._target = None

    @_holds_on_interrupt
    def home(self) -> None:
        """`$H`: the ok arrives when homing is complete."""
        if self._fault:
            raise MotionRefused(f"homing refused: {self._fault_error()}")
        with self._lock:
            self._target = None  # homing moves: no position expectation until it is done
        self._command("$H", timeout_s=self.config.homing_s)
        st = self._fresh_status(self.config.connect_s)
        with self._lock:
            self._target = self._work_positions(st) if st else None

    @_holds_on_interrupt
    def jog(self, delta: AxisPositions, feed: float | None = None) -> None:
        """`$J=G91 ...` by `delta` (mm, deg); feed in units/min over the vector (computed
        from jog_rate_fraction of the axis rates when None)."""
        with self._lock:
            self._refuse_if_unsafe()
            start = self._target or self._work_positions(self._status)
            target = AxisPositions(**{n: getattr(start, n) + getattr(delta, n) for n in AXES})
            self._check_target(target, start)
            d = {ax.letter: round(getattr(delta, ax.name), self.config.decimals)
                 for ax in self.config.axes if abs(getattr(delta, ax.name)) > 0}
            if not d:
                return
            rates = {ax.letter: ax.max_rate_per_min for ax in self.config.axes}
            f, t_min = P.feed_for_move(d, rates, self.config.jog_rate_fraction)
            if feed is not None:
                t_min *= f / feed
                f = feed
            self._target = target
            self.last_move_s = t_min * 60
        self._command(P.format_jog(d, f, self.config.decimals))

    def jog_cancel(self) -> None:
        """0x85; if the controller stays in Jog (a known GRBL failure), reset and unlock."""
        with self._lock:
            self._target = None  # it stops short of the jog target: no idle position check
        t0 = time.monotonic()
        self._try_write(P.RT_JOG_CANCEL)
        deadline = t0 + self.config.jog_cancel_s
        with self._cv:
            while time.monotonic() < deadline:
                if self._status_t > t0 and self._status.state not in ("Jog",):
                    self._target = None
                    return
                self._cv.wait(0.05)
        self._warn(f"controller still in Jog {self.config.jog_cancel_s} s after a jog cancel: "
                   "falling back to soft reset and unlock")
        self._soft_reset_wait()
        st = self._fresh_status(self.config.connect_s)
        if st is not None and st.state == "Alarm":
            self._command("$X")
        with self._lock:
            self._target = None

    def set_origin_here(self) -> None:
        """Make the current position the work origin of every axis (G10 L20 P1 ... = 0)."""
        words = " ".join(f"{ax.letter}0" for ax in self.config.axes)
        self._command(f"G10 L20 P1 {words}")
        st = self._fresh_status(self.config.connect_s)
        with self._lock:
            self._target = self._work_positions(st) if st else None

    def machine_positions(self) -> AxisPositions:
        """The simulated controller's true positions (sim only)."""
        if self.simulator is None:
            raise RobotError("machine_positions() is only available for the simulator")
        return self.simulator.machine_positions()
