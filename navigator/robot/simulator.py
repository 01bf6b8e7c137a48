"""An in-repo controller that speaks the grblHAL dialect behind a pseudo-terminal.

The very same serial driver talks to it. It moves in (scaled) real time at the configured
rates and accelerations, enforces soft limits, raises alarms, and can inject faults.
Behaviour follows grblHAL core protocol.c / report.c (sticky error at compatibility level 0,
critical alarms block everything but a reset, '?' may go unanswered, ALARM:3 on a reset in
motion, jog cancel, feed hold cancels a jog).
"""

from __future__ import annotations

import math
import os
import re
import select
import threading
import time
import tty
from collections import deque
from dataclasses import dataclass

from navigator.robot.base import AxisPositions
from navigator.robot.config import RobotConfig
from navigator.robot.protocol import CRITICAL_ALARMS

BANNER = "GrblHAL 1.1f ['$' or '$HELP' for help]"
VERSION = "1.1f.20251201"
LINE_MAX = 256


@dataclass
class _Block:
    start: list[float]
    target: list[float]
    length: float
    unit: list[float]
    v_nom: float  # units/s along the vector
    accel: float  # units/s^2 along the vector
    jog: bool = False
    home: bool = False
    line_number: int = 0


class SimulatedController:
    """A grblHAL-like controller in a background thread, reachable at `start()`'s pty path.

    speedup: simulated seconds per wall-clock second. `machine_positions()` gives the true
    motor positions (thread-safe). Fault-injection methods are at the end of the class.
    """

    def __init__(self, config: RobotConfig, speedup: float | None = None, *,
                 axes: str | None = None, rx_buffer: int | None = None,
                 planner_blocks: int | None = None, soft_limits: bool = True,
                 homing: bool = True, start_in_alarm: bool = False,
                 limits: dict[str, tuple[float, float]] | None = None,
                 settings: dict[int, float] | None = None, tick_s: float = 0.002):
        self.config = config
        self.speedup = float(speedup or config.sim_speedup)
        self.letters = (axes or config.sim_axes).upper()
        self.rx_size = rx_buffer or config.sim_rx_buffer_bytes
        self.planner_blocks = planner_blocks or config.sim_planner_blocks
        self.tick_s = tick_s
        n = len(self.letters)
        by_letter = {a.letter: a for a in config.axes}
        self._rate = [by_letter[c].max_rate_per_min / 60 if c in by_letter else 1000 / 60
                      for c in self.letters]
        self._acc = [by_letter[c].acceleration_per_s2 if c in by_letter else 100.0
                     for c in self.letters]
        self._lim = [(by_letter[c].min, by_letter[c].max) if c in by_letter else (-1000.0, 1000.0)
                     for c in self.letters]
        for name, (lo, hi) in (limits or {}).items():
            self._lim[self.letters.index(config.axis(name).letter)] = (lo, hi)
        self._dof_index = {a.name: self.letters.index(a.letter) for a in config.axes
                           if a.letter in self.letters}
        self.settings: dict[int, float] = {0: 10, 1: 25, 10: 511, 11: 0.01, 12: 0.002, 13: 0,
                                           20: int(soft_limits), 21: 0, 22: int(homing),
                                           23: 0, 24: 25, 25: 500, 27: 1, 32: 0, 39: 1}
        rotary = 0
        for i, c in enumerate(self.letters):
            a = by_letter.get(c)
            self.settings[100 + i] = a.steps_per_unit if a else 250.0
            self.settings[110 + i] = self._rate[i] * 60
            self.settings[120 + i] = self._acc[i]
            self.settings[130 + i] = self._lim[i][1] - self._lim[i][0]
            if a and a.rotary:
                rotary |= 1 << i
        self.settings[376] = rotary
        self.settings.update(settings or {})
        self._lock = threading.RLock()
        self._changed = threading.Condition(self._lock)
        self._pos = [0.0] * n
        self._wco = [0.0] * n
        self._planner: deque[_Block] = deque()
        self._s = 0.0
        self._v = 0.0
        self._holding = False
        self._state = "Alarm" if start_in_alarm else "Idle"
        self._alarm = 11 if start_in_alarm else 0
        self._critical = False
        self._check = False
        self._sticky = 0
        self._rx = bytearray()
        self._out = bytearray()
        self._status_req = False
        self._reports = 0
        self._modal = self._default_modal()
        self._home_ok_pending = False
        self._eol = 0
        self._plan_pos = list(self._pos)
        # logs (tests read them)
        self._lines: list[str] = []
        self._realtime: list[bytes] = []
        self.rx_overflows = 0
        # faults
        self._drop_out: list[list] = []
        self._corrupt_out: list[list] = []
        self._drop_in: list[list] = []
        self._miss_status = 0
        self._stall_until: float | None = None
        self._stalled_forever = False
        self._stall_buf = bytearray()
        self.ignore_jog_cancel = False
        self._disconnected = False
        self._master: int | None = None
        self._slave: int | None = None
        self.port: str | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> str:
        """Open a pty pair, start the controller thread, return the path to connect to."""
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.port = os.ttyname(slave)
        with self._lock:
            self._send(BANNER)  # printed at power-up, before anyone listens
        self._thread = threading.Thread(target=self._run, name="grblhal-sim", daemon=True)
        self._thread.start()
        return self.port

    def stop(self) -> None:
        self._stop.set()
        if self._thread:
            self._thread.join(timeout=2)
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None

    # ------------------------------------------------------------------ public views
    def machine_positions(self) -> AxisPositions:
        """True axis positions (mm, deg) in machine coordinates."""
        with self._lock:
            return AxisPositions(**{name: self._pos[i] for name, i in self._dof_index.items()})

    @property
    def state(self) -> str:
        with self._lock:
            return self._state

    def received_lines(self) -> list[str]:
        """Every line received (after the realtime bytes were picked off), in order."""
        with self._lock:
            return list(self._lines)

    def received_realtime(self) -> list[bytes]:
        with self._lock:
            return list(self._realtime)

    def wait_for(self, predicate, timeout_s: float = 10.0) -> bool:
        """Block until predicate(self) is true (checked on every controller tick)."""
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while not predicate(self):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._changed.wait(min(left, 0.05))
        return True

    def wait_state(self, state: str, timeout_s: float = 10.0) -> bool:
        return self.wait_for(lambda s: s._state == state, timeout_s)

    # ------------------------------------------------------------------ thread
    def _run(self) -> None:
        last = time.monotonic()
        while not self._stop.is_set():
            data = b""
            fd = self._master
            if not self._disconnected and fd is not None:
                try:
                    r, _, _ = select.select([fd], [], [], self.tick_s)
                    if r:
                        data = os.read(fd, 4096)
                except (OSError, ValueError, TypeError):
                    time.sleep(self.tick_s)  # no reader on the slave side (EIO): wait
            else:
                time.sleep(self.tick_s)
            now = time.monotonic()
            dt, last = (now - last) * self.speedup, now
            with self._lock:
                stalled = self._stalled_forever or (self._stall_until is not None
                                                    and now < self._stall_until)
                if stalled:
                    self._stall_buf += data
                else:
                    if self._stall_until is not None:
                        self._stall_until = None
                    data, self._stall_buf = bytes(self._stall_buf) + data, bytearray()
                    for b in data:
                        self._rx_byte(b)
                    self._advance(dt)
                    self._process_lines()
                    if self._status_req:
                        self._status_req = False
                        self._send(self._status_report())
                self._flush()
                self._changed.notify_all()

    def _flush(self) -> None:
        if not self._out or self._disconnected or self._master is None:
            return
        try:
            n = os.write(self._master, bytes(self._out))
            del self._out[:n]
        except BlockingIOError:
            pass
        except OSError:
            self._out.clear()

    def _send(self, line: str) -> None:
        for rule in self._drop_out:
            if rule[1] > 0 and re.search(rule[0], line):
                rule[1] -= 1
                return
        for rule in self._corrupt_out:
            if rule[1] > 0 and re.search(rule[0], line):
                rule[1] -= 1
                line = line[:1] + "#" + line[2:] if len(line) > 2 else "#" + line
        self._out += (line + "\r\n").encode("latin-1")

    # ------------------------------------------------------------------ input bytes
    def _rx_byte(self, b: int) -> None:
        c = bytes([b])
        if c in (b"?", b"!", b"~", b"\x18", b"\x85", b"\x87") or b >= 0x80:
            self._realtime.append(c)
        if c in (b"?", b"\x87"):
            if self._miss_status:
                self._miss_status -= 1
            else:
                self._status_req = True
        elif c == b"!":
            self._feed_hold()
        elif c == b"~":
            if self._state == "Hold" and self._v == 0 and not self._critical:
                self._holding = False
                self._state = "Run" if self._planner else "Idle"
        elif c == b"\x18":
            self._soft_reset()
        elif c == b"\x85":
            if self._state == "Jog" and not self.ignore_jog_cancel:
                self._holding = True  # decelerate, then flush the jog (see _advance)
        elif b >= 0x80:
            pass  # override commands: accepted, no effect here
        elif len(self._rx) >= self.rx_size:
            self.rx_overflows += 1
        else:
            self._rx.append(b)

    def _feed_hold(self) -> None:
        if self._state in ("Run", "Jog", "Home") and not self._critical:
            self._holding = True
            if self._state == "Run":
                self._state = "Hold"

    def _soft_reset(self) -> None:
        moving = self._state in ("Run", "Jog", "Home") or (self._state == "Hold" and self._v > 0)
        if moving:
            self._alarm = 6 if self._state == "Home" else 3
            self._send(f"ALARM:{self._alarm}")
        next_state = "Alarm" if (moving or self._state in ("Alarm", "Sleep")) else "Idle"
        if self._state == "Sleep":
            self._alarm = self._alarm or 3
        self._planner.clear()
        self._rx.clear()
        self._s = self._v = 0.0
        self._holding = self._critical = self._check = self._home_ok_pending = False
        self._sticky = 0
        self._modal = self._default_modal()
        self._plan_pos = list(self._pos)
        self._reports = 0
        self._state = next_state
        self._send(BANNER)
        if next_state == "Alarm":
            self._send("[MSG:'$H'|'$X' to unlock]")

    # ------------------------------------------------------------------ motion
    def _advance(self, dt: float) -> None:
        while dt > 0 and self._planner and not self._critical:
            blk = self._planner[0]
            rem = blk.length - self._s
            if self._holding:
                self._v = max(0.0, self._v - blk.accel * dt)
                self._s = min(blk.length, self._s + self._v * dt)
                dt = 0
                for i in range(len(self._pos)):
                    self._pos[i] = blk.start[i] + blk.unit[i] * self._s
                if self._v == 0:
                    if blk.jog:  # jog cancel / feed hold during a jog: flush jogs, go Idle
                        self._planner.clear()
                        self._holding = False
                        self._s = 0.0
                        self._plan_pos = None
                        self._state = "Idle"
                    else:
                        self._state = "Hold"
                continue
            else:
                if self._v * self._v / (2 * blk.accel) >= rem:
                    self._v = math.sqrt(max(0.0, 2 * blk.accel * rem))
                else:
                    self._v = min(blk.v_nom, self._v + blk.accel * dt)
                step = self._v * dt
                if rem <= 1e-12 or step >= rem:
                    used = rem / self._v if self._v > 0 else 0.0
                    dt -= max(used, 1e-9)
                    self._planner.popleft()
                    self._s = self._v = 0.0
                    self._pos = list(blk.target)
                    if blk.home:
                        self._home_ok_pending = False
                        self._send("ok")
                    if not self._planner:
                        self._state = "Idle"
                    continue
                self._s += step
                dt = 0
            for i in range(len(self._pos)):
                self._pos[i] = blk.start[i] + blk.unit[i] * self._s
        if self._plan_pos is None:
            self._plan_pos = list(self._pos)

    def _queue(self, target: list[float], feed_per_min: float | None, *, jog=False,
               home=False, line_number=0, inverse_time=False) -> None:
        start = list(self._plan_pos)
        delta = [t - s for t, s in zip(target, start)]
        length = math.sqrt(sum(d * d for d in delta))
        if length <= 1e-9:
            return
        unit = [d / length for d in delta]
        v = math.inf
        if feed_per_min is not None:
            v = (length * feed_per_min if inverse_time else feed_per_min) / 60
        for u, r in zip(unit, self._rate):
            if abs(u) > 1e-12:
                v = min(v, r / abs(u))
        acc = min(a / abs(u) for u, a in zip(unit, self._acc) if abs(u) > 1e-12)
        self._planner.append(_Block(start, list(target), length, unit, v, acc, jog, home,
                                    line_number))
        self._plan_pos = list(target)
        if not self._holding:
            self._state = "Jog" if jog else ("Home" if home else "Run")
        elif self._state == "Idle":
            self._state = "Hold"

    # ------------------------------------------------------------------ lines
    @staticmethod
    def _default_modal() -> dict:
        return {"motion": 0, "absolute": True, "inverse_time": False, "feed": 0.0, "inch": False}

    def _process_lines(self) -> None:
        while not self._critical and not self._home_ok_pending:
            ends = [p for p in (self._rx.find(b"\n"), self._rx.find(b"\r")) if p >= 0]
            if not ends or len(self._planner) >= self.planner_blocks:
                return
            i = min(ends)
            raw = bytes(self._rx[:i]).decode("latin-1")
            eol = self._rx[i]
            if self._needs_sync(raw) and (self._planner or self._state not in ("Idle", "Alarm",
                                                                               "Check")):
                return  # waits for the planner to drain (protocol_buffer_synchronize)
            del self._rx[:i + 1]
            if raw == "" and self._eol and self._eol != eol:
                self._eol = 0  # second half of a CR LF pair: not an empty line
                continue
            self._eol = eol
            self._lines.append(raw)
            for rule in self._drop_in:
                if rule[2] > 0 and re.search(rule[0], raw):
                    rule[2] -= 1
                    k = raw.find(rule[1])
                    if k >= 0:
                        raw = raw[:k + 1] + raw[k + 2:]
            self._line(raw)

    @staticmethod
    def _needs_sync(raw: str) -> bool:
        s = "".join(raw.split()).upper()
        return (s.startswith(("$H", "$X", "$C", "$SLP", "$RST")) or re.match(r"\$\d+=", s)
                is not None or "G10" in s)

    def _reply(self, code: int) -> None:
        self._send("ok" if code == 0 else f"error:{code}")

    def _line(self, raw: str) -> None:
        text = re.sub(r"\([^)]*\)", "", raw).split(";")[0]
        text = "".join(text.split()).upper()
        if len(raw) > LINE_MAX:
            self._sticky = 11
            return self._reply(11)
        if text == "":
            self._sticky = 0
            return self._reply(0)
        if text.startswith("$"):
            code = self._system(text)
            self._sticky = code
            if code >= 0:
                self._reply(code)
            return
        if self._state in ("Alarm", "Jog", "Sleep"):
            self._sticky = 9
            return self._reply(9)
        if self._sticky:
            return self._reply(self._sticky)
        code = self._gcode(text)
        self._sticky = code
        if code >= 0:
            self._reply(code)

    def _system(self, t: str) -> int:
        idle_like = self._state in ("Idle", "Alarm", "Check")
        if t == "$":
            self._send("[HLP:$$ $# $G $I $N $x=val $Nx=line $J=line $SLP $C $X $H ~ ! ? ctrl-x]")
            return 0
        if t == "$I":
            self._send(f"[VER:{VERSION}:navigator-sim]")
            self._send(f"[OPT:VNMHSL,{self.planner_blocks},{self.rx_size},{len(self.letters)},0]")
            self._send(f"[AXS:{len(self.letters)}:{self.letters}]")
            self._send("[NEWOPT:ENUMS,RT+,HOME,SED]")
            self._send("[FIRMWARE:grblHAL]")
            self._send("[DRIVER:navigator simulated controller]")
            return 0
        if t == "$$":
            for k in sorted(self.settings):
                v = self.settings[k]
                text = f"{int(v)}" if float(v).is_integer() and (k < 100 or k >= 300) \
                    else f"{v:.3f}"
                self._send(f"${k}={text}")
            return 0
        if t == "$G":
            m = self._modal
            self._send(f"[GC:G{m['motion']} G54 G17 {'G20' if m['inch'] else 'G21'} "
                       f"{'G90' if m['absolute'] else 'G91'} {'G93' if m['inverse_time'] else 'G94'}"
                       f" M5 M9 T0 F{m['feed']:g} S0]")
            return 0
        if t == "$#":
            w = ",".join(f"{v:.3f}" for v in self._wco)
            self._send(f"[G54:{w}]")
            self._send("[G92:" + ",".join("0.000" for _ in self._wco) + "]")
            return 0
        if t == "$N":
            self._send("$N0=")
            self._send("$N1=")
            return 0
        if t.startswith("$J="):
            return self._jog(t[3:])
        if not idle_like:
            return 8
        if t == "$X":
            if self._state == "Alarm":
                self._state = "Idle"
                self._alarm = 0
                self._send("[MSG:Caution: Unlocked]")
            return 0
        if t == "$H":
            if not self.settings.get(22):
                return 5
            home = [min(max(0.0, lo), hi) for lo, hi in self._lim]
            self._state = "Idle"
            self._alarm = 0
            self._plan_pos = list(self._pos)
            self._queue(home, None, home=True)
            if not self._planner:
                return 0
            self._home_ok_pending = True
            return -1  # ok when homing completes
        if t == "$C":
            if self._state == "Check":
                self._send("[MSG:Disabled]")
                self._reply(0)
                self._state = "Idle"
                self._soft_reset()
                return -1
            self._state = "Check"
            self._send("[MSG:Enabled]")
            return 0
        if t == "$SLP":
            self._send("[MSG:Sleeping]")
            self._state = "Sleep"
            return 0
        m = re.fullmatch(r"\$(\d+)=([-+]?\d*\.?\d+)", t)
        if m:
            k = int(m.group(1))
            if k not in self.settings:
                return 3
            self.settings[k] = float(m.group(2))
            return 0
        if t.startswith("$RST="):
            return 0
        return 3

    def _words(self, t: str) -> list[tuple[str, float]] | int:
        words = []
        for m in re.finditer(r"([A-Z])([-+]?(\d+\.?\d*|\.\d+))|(.)", t):
            if m.group(4) is not None:
                return 1 if not m.group(4).isalpha() else 2
            words.append((m.group(1), float(m.group(2))))
        return words

    def _targets(self, axes: dict[str, float], absolute: bool, machine: bool, inch: bool):
        k = 25.4 if inch else 1.0
        base = list(self._plan_pos)
        out = list(base)
        for letter, v in axes.items():
            i = self.letters.index(letter)
            if machine:
                out[i] = v * k
            elif absolute:
                out[i] = v * k + self._wco[i]
            else:
                out[i] = base[i] + v * k
        return out

    def _outside(self, target: list[float]) -> bool:
        return any(not lo - 1e-6 <= t <= hi + 1e-6 for t, (lo, hi) in zip(target, self._lim))

    def _jog(self, body: str) -> int:
        if self._state not in ("Idle", "Jog"):
            return 8
        words = self._words(body)
        if isinstance(words, int):
            return words
        absolute, inch, machine, feed, axes = self._modal["absolute"], self._modal["inch"], False, None, {}
        for letter, v in words:
            if letter == "G":
                if v == 90: absolute = True  # noqa: E701
                elif v == 91: absolute = False  # noqa: E701
                elif v == 20: inch = True  # noqa: E701
                elif v == 21: inch = False  # noqa: E701
                elif v == 53: machine = True  # noqa: E701
                else: return 16  # noqa: E701
            elif letter == "F":
                feed = v
            elif letter in self.letters:
                if letter in axes:
                    return 25
                axes[letter] = v
            else:
                return 16
        if feed is None or not axes:
            return 16 if feed is not None else 22
        if self._plan_pos is None:
            self._plan_pos = list(self._pos)
        target = self._targets(axes, absolute, machine, inch)
        if self.settings.get(20) and self._outside(target):
            return 15
        self._queue(target, feed * (25.4 if inch else 1.0), jog=True)
        return 0

    def _gcode(self, t: str) -> int:
        words = self._words(t)
        if isinstance(words, int):
            return words
        m = self._modal
        gs, axes, feed, p_word, l_word, n_word, mcodes = [], {}, None, None, None, None, []
        for letter, v in words:
            if letter == "G":
                gs.append(v)
            elif letter == "M":
                mcodes.append(v)
            elif letter == "F":
                feed = v
            elif letter == "N":
                if not (v.is_integer() and 1 <= v <= 9_999_999) and v != 0:
                    return 27
                n_word = int(v)
            elif letter == "P":
                p_word = v
            elif letter == "L":
                l_word = v
            elif letter in self.letters:
                if letter in axes:
                    return 25
                axes[letter] = v
            else:
                return 20
        groups = {"motion": [g for g in gs if g in (0, 1)], "dist": [g for g in gs if g in (90, 91)],
                  "feed": [g for g in gs if g in (93, 94)], "units": [g for g in gs if g in (20, 21)]}
        known = {0, 1, 4, 10, 17, 20, 21, 53, 54, 90, 91, 93, 94}
        if any(g not in known for g in gs):
            return 20
        if any(len(v) > 1 for v in groups.values()):
            return 21
        if any(c not in (0, 2, 30) for c in mcodes):
            return 20
        new = dict(m)
        if groups["dist"]:
            new["absolute"] = groups["dist"][0] == 90
        if groups["feed"]:
            new["inverse_time"] = groups["feed"][0] == 93
        if groups["units"]:
            new["inch"] = groups["units"][0] == 20
        if groups["motion"]:
            new["motion"] = int(groups["motion"][0])
        if feed is not None:
            if feed < 0:
                return 4
            new["feed"] = feed * (25.4 if new["inch"] and not new["inverse_time"] else 1.0)
        elif new["inverse_time"] and new["motion"] == 1 and axes:
            return 22  # G93: every G1 needs its own F
        if 10 in gs:
            if l_word != 20 or p_word not in (0, 1) or not axes:
                return 28
            if self._plan_pos is None:
                self._plan_pos = list(self._pos)
            for letter, v in axes.items():
                i = self.letters.index(letter)
                self._wco[i] = self._pos[i] - v * (25.4 if new["inch"] else 1.0)
            self._reports = 0
            self._modal = new
            return 0
        if (p_word is not None or l_word is not None) and 4 not in gs:
            return 36
        self._modal = new
        if mcodes and any(c in (2, 30) for c in mcodes):
            self._send("[MSG:Pgm End]")
        if not axes:
            return 0
        if new["motion"] == 1 and new["feed"] <= 0:
            return 22
        if self._plan_pos is None:
            self._plan_pos = list(self._pos)
        target = self._targets(axes, new["absolute"], 53 in gs, new["inch"])
        if self.settings.get(20) and self._outside(target):
            self._alarm_now(2)
            return -1  # critical: no reply to the line
        if self._check:
            return 0
        feed_per_min = new["feed"] if new["motion"] == 1 else None
        self._queue(target, feed_per_min, line_number=n_word or 0,
                    inverse_time=new["inverse_time"] and new["motion"] == 1)
        return 0

    def _alarm_now(self, code: int) -> None:
        self._planner.clear()
        self._s = self._v = 0.0
        self._holding = False
        self._plan_pos = list(self._pos)
        self._state = "Alarm"
        self._alarm = code
        self._send(f"ALARM:{code}")
        if code in CRITICAL_ALARMS:
            self._critical = True
            self._send("[MSG:Reset to continue]")

    # ------------------------------------------------------------------ reports
    def _status_report(self) -> str:
        st = self._state
        if st == "Hold":
            st = f"Hold:{0 if self._v == 0 else 1}"
        elif st == "Alarm" and self._alarm:
            st = f"Alarm:{self._alarm}"
        parts = [st, "MPos:" + ",".join(f"{p:.3f}" for p in self._pos),
                 f"Bf:{self.planner_blocks - len(self._planner)},{self.rx_size - len(self._rx)}"]
        if self._planner and self._planner[0].line_number:
            parts.append(f"Ln:{self._planner[0].line_number}")
        parts.append(f"FS:{self._v * 60:.0f},0")
        busy = self._state in ("Run", "Jog", "Hold", "Home")
        if self._reports % (30 if busy else 10) == 0:
            parts.append("WCO:" + ",".join(f"{w:.3f}" for w in self._wco))
        elif self._reports % (20 if busy else 10) == 1:
            parts.append("Ov:100,100,100")
        self._reports += 1
        return "<" + "|".join(parts) + ">"

    # ------------------------------------------------------------------ fault injection
    def drop_output(self, pattern: str = "^ok$", count: int = 1) -> None:
        """Drop the next `count` outgoing lines matching the regex `pattern`."""
        with self._lock:
            self._drop_out.append([pattern, count])

    def corrupt_output(self, pattern: str = "^ok$", count: int = 1) -> None:
        """Corrupt (one byte replaced) the next `count` outgoing lines matching `pattern`."""
        with self._lock:
            self._corrupt_out.append([pattern, count])

    def drop_input_byte(self, pattern: str = r"G1", after: str = "X", count: int = 1) -> None:
        """Drop the byte following `after` in the next `count` received lines matching."""
        with self._lock:
            self._drop_in.append([pattern, after, count])

    def miss_status(self, count: int = 1) -> None:
        """Ignore the next `count` '?' requests (a huge count: never answer)."""
        with self._lock:
            self._miss_status = count

    def stall(self, seconds: float | None = None) -> None:
        """Freeze the controller (no input, no output, no motion); None: forever."""
        with self._lock:
            if seconds is None:
                self._stalled_forever = True
            else:
                self._stall_until = time.monotonic() + seconds

    def disconnect(self) -> None:
        """Pull the cable: close the pty master. The controller keeps executing its queue."""
        with self._lock:
            self._disconnected = True
            if self._master is not None:
                try:
                    os.close(self._master)
                except OSError:
                    pass
                self._master = None

    def raise_alarm(self, code: int = 1) -> None:
        """Raise ALARM:code now (1: hard limit, critical: stops everything until a reset)."""
        with self._lock:
            self._alarm_now(code)

    def controller_reset(self) -> None:
        """The controller resets by itself (watchdog, brown-out): banner, queue lost."""
        with self._lock:
            self._soft_reset()
