"""The grblHAL / GRBL 1.1 line protocol: parse what the controller says, format what we send.

Pure functions, no I/O. Grammar from gnea/grbl doc/markdown/interface.md and grblHAL core
(report.c `report_realtime_status`, protocol.c, errors.h, alarms.h).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

# Realtime bytes: never queued, never answered with ok (interface.md, grblHAL protocol.c).
RT_STATUS = b"?"
RT_FEED_HOLD = b"!"
RT_CYCLE_START = b"~"
RT_SOFT_RESET = b"\x18"
RT_JOG_CANCEL = b"\x85"
RT_STATUS_ALL = b"\x87"  # grblHAL: status report with every field

STATES = ("Idle", "Run", "Hold", "Jog", "Alarm", "Door", "Check", "Home", "Sleep", "Tool")
MOVING_STATES = ("Run", "Jog", "Home")

# Sub-state meanings (interface.md "Machine State"; grblHAL adds Run:1/2 and Alarm:N).
SUBSTATES = {
    ("Hold", 0): "hold complete, ready to resume",
    ("Hold", 1): "hold in progress (a reset now throws an alarm)",
    ("Door", 0): "door closed, ready to resume",
    ("Door", 1): "machine stopped, door still ajar",
    ("Door", 2): "door opened, hold or parking retract in progress",
    ("Door", 3): "door closed and resuming",
    ("Run", 1): "feed hold pending",
    ("Run", 2): "probing",
}

ERRORS = {
    1: "G-code word without a letter", 2: "bad or missing number", 3: "'$' command not recognised",
    4: "negative value", 5: "homing not enabled ($22)", 6: "step pulse too short",
    7: "settings read failed, defaults restored", 8: "'$' command needs Idle",
    9: "G-code locked out during alarm or jog", 10: "soft limits need homing enabled",
    11: "line too long", 12: "step rate too high", 13: "safety door open",
    14: "line too long for storage", 15: "jog target exceeds machine travel",
    16: "invalid jog command", 17: "setting disabled in laser mode", 18: "reset asserted",
    19: "non-positive value", 20: "unsupported G-code", 21: "two G-codes of one modal group",
    22: "feed rate not set", 23: "value must be an integer", 24: "two commands need axis words",
    25: "G-code word repeated", 26: "axis words missing", 27: "line number out of range",
    28: "P or L word missing", 29: "unsupported work coordinate system",
    30: "G53 needs G0 or G1", 31: "unused axis words with G80", 32: "arc without plane axes",
    33: "invalid motion target", 34: "arc radius error", 35: "arc offset missing",
    36: "unused words in block", 37: "G43.1 axis error", 38: "tool number too large",
    39: "value out of range", 40: "tool change pending", 41: "spindle not running",
    42: "illegal plane", 43: "feed rate too high", 44: "RPM out of range",
    45: "limit switch engaged", 46: "homing required", 47: "tool error",
    48: "value word conflict", 49: "self test failed", 50: "emergency stop",
    51: "motor fault", 52: "setting value out of range", 53: "setting disabled",
    54: "invalid retract position", 55: "illegal homing configuration",
    56: "coordinate system locked", 79: "not allowed during a critical event",
}

ALARMS = {
    1: "hard limit triggered (position likely lost, re-home)",
    2: "soft limit: motion target exceeds machine travel (position kept)",
    3: "reset while in motion (position may be lost, re-home)",
    4: "probe fail (initial state)", 5: "probe fail (no contact)",
    6: "homing fail: reset during homing", 7: "homing fail: door opened",
    8: "homing fail: could not clear the limit switch",
    9: "homing fail: limit switch not found", 10: "emergency stop",
    11: "homing required", 12: "limit switch engaged at start-up",
    13: "probe protection", 14: "spindle at speed timeout", 15: "homing fail (auto-squaring)",
    16: "self test failed", 17: "motor fault", 18: "homing fail",
}

# Alarms after which grblHAL blocks everything but a reset ("[MSG:Reset to continue]").
CRITICAL_ALARMS = (1, 2, 10, 17)


def error_text(code: int) -> str:
    """Human description of `error:code`."""
    return f"error:{code} ({ERRORS.get(code, 'unknown error code')})"


def alarm_text(code: int) -> str:
    """Human description of `ALARM:code`."""
    return f"ALARM:{code} ({ALARMS.get(code, 'unknown alarm code')})"


@dataclass(frozen=True)
class StatusReport:
    """One `<...>` real-time report. Positions in controller axis order, mm / deg.

    `mpos`/`wpos`: whichever the report carried (the other is None); `wco` only when sent.
    `fields` keeps every field as raw text, including the ones not decoded here.
    """

    state: str
    substate: int | None = None
    mpos: tuple[float, ...] | None = None
    wpos: tuple[float, ...] | None = None
    wco: tuple[float, ...] | None = None
    buffer_blocks: int | None = None
    buffer_bytes: int | None = None
    line_number: int | None = None
    feed: float | None = None
    spindle: float | None = None
    pins: str = ""
    overrides: tuple[int, ...] | None = None
    accessories: str = ""
    fields: dict[str, str] = field(default_factory=dict)
    raw: str = ""

    def machine(self, wco: tuple[float, ...] | None) -> tuple[float, ...] | None:
        """Machine position: MPos, or WPos + WCO (WPos = MPos - WCO, interface.md)."""
        if self.mpos is not None:
            return self.mpos
        w = self.wco or wco
        if self.wpos is None or w is None or len(w) != len(self.wpos):
            return None
        return tuple(p + o for p, o in zip(self.wpos, w))


class ParseError(ValueError):
    """A line that claims a type (e.g. starts with '<') but breaks its grammar."""


_NUM = re.compile(r"^[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")


def _float(text: str) -> float:
    if not _NUM.match(text):
        raise ParseError(f"not a number: {text!r}")
    value = float(text)
    if not math.isfinite(value):
        raise ParseError(f"not finite: {text!r}")
    return value


def _floats(text: str) -> tuple[float, ...]:
    return tuple(_float(v) for v in text.split(","))


def _int(text: str) -> int:
    if not re.fullmatch(r"[+-]?\d+", text):
        raise ParseError(f"not an integer: {text!r}")
    return int(text)


def parse_status(line: str) -> StatusReport:
    """Parse `<State[:sub]|MPos:..|Bf:..|FS:..|...>`; fields optional, in any order."""
    line = line.strip()
    if len(line) < 3 or line[0] != "<" or line[-1] != ">":
        raise ParseError(f"status report not enclosed in <>: {line!r}")
    parts = line[1:-1].split("|")
    head = parts[0]
    state, _, sub = head.partition(":")
    if state not in STATES:
        raise ParseError(f"unknown machine state {state!r} in {line!r}")
    substate = _int(sub) if sub else None
    kw: dict = {}
    fields: dict[str, str] = {}
    for part in parts[1:]:
        name, sep, value = part.partition(":")
        if not name:
            raise ParseError(f"empty field in {line!r}")
        fields[name] = value if sep else ""
        if name == "MPos":
            kw["mpos"] = _floats(value)
        elif name == "WPos":
            kw["wpos"] = _floats(value)
        elif name == "WCO":
            kw["wco"] = _floats(value)
        elif name == "Bf":
            vals = value.split(",")
            if len(vals) != 2:
                raise ParseError(f"Bf needs blocks,bytes: {part!r}")
            kw["buffer_blocks"], kw["buffer_bytes"] = _int(vals[0]), _int(vals[1])
        elif name == "Ln":
            kw["line_number"] = _int(value)
        elif name == "F":
            kw["feed"] = _float(value)
        elif name == "FS":  # feed, programmed spindle[, actual spindle] (grblHAL)
            vals = _floats(value)
            if len(vals) < 2:
                raise ParseError(f"FS needs feed,speed: {part!r}")
            kw["feed"], kw["spindle"] = vals[0], vals[1]
        elif name == "Pn":
            kw["pins"] = value
        elif name == "Ov":
            vals = tuple(_int(v) for v in value.split(","))
            if len(vals) < 3:
                raise ParseError(f"Ov needs feed,rapid,spindle: {part!r}")
            kw["overrides"] = vals
        elif name == "A":
            kw["accessories"] = value
    if "mpos" not in kw and "wpos" not in kw:
        raise ParseError(f"status report without MPos or WPos: {line!r}")
    pos = kw.get("mpos") or kw.get("wpos")
    if "wco" in kw and len(kw["wco"]) != len(pos):
        raise ParseError(f"WCO and position have different axis counts: {line!r}")
    return StatusReport(state=state, substate=substate, fields=fields, raw=line, **kw)


@dataclass(frozen=True)
class Response:
    """One classified line from the controller.

    kind: ok | error | alarm | status | message | feedback | banner | setting | startup | unknown.
    code: error/alarm number; text: payload; status: the parsed report for kind "status".
    """

    kind: str
    raw: str
    code: int | None = None
    text: str = ""
    status: StatusReport | None = None
    name: str = ""


_BANNER = re.compile(r"^(Grbl|GrblHAL|grblHAL)\s+(\S+)")
_SETTING = re.compile(r"^\$(\d+)=(.*)$")


def parse_line(line: str) -> Response:
    """Classify one line (without its line ending). Never raises: bad lines are `unknown`."""
    raw = line
    line = line.strip()
    if line == "ok":
        return Response("ok", raw)
    if line.startswith("error:"):
        try:
            return Response("error", raw, code=_int(line[6:]))
        except ParseError:
            return Response("unknown", raw, text="malformed error line")
    if line.startswith("ALARM:"):
        try:
            return Response("alarm", raw, code=_int(line[6:]))
        except ParseError:
            return Response("unknown", raw, text="malformed alarm line")
    if line.startswith("<"):
        try:
            return Response("status", raw, status=parse_status(line))
        except ParseError as err:
            return Response("unknown", raw, text=f"bad status report: {err}")
    if line.startswith("[") and line.endswith("]"):
        name, _, text = line[1:-1].partition(":")
        if name == "MSG":
            return Response("message", raw, text=text, name=name)
        return Response("feedback", raw, text=text, name=name)
    m = _BANNER.match(line)
    if m:
        return Response("banner", raw, text=line, name=m.group(2))
    m = _SETTING.match(line)
    if m:
        return Response("setting", raw, code=int(m.group(1)), text=m.group(2))
    if line.startswith(">"):  # startup line executed: ">G54:ok" (not counted as a stream ok)
        return Response("startup", raw, text=line[1:])
    return Response("unknown", raw, text="unrecognised line")


@dataclass(frozen=True)
class BuildInfo:
    """What `$I` told us: version, option letters, planner blocks, RX buffer, axis letters."""

    version: str = ""
    options: str = ""
    planner_blocks: int | None = None
    rx_buffer: int | None = None
    axes: str = ""
    firmware: str = ""


def parse_build_info(lines: list[str]) -> BuildInfo:
    """Decode `[VER:..]`, `[OPT:letters,blocks,rxbuffer[,naxis,ntools]]`, `[AXS:n:XYZAB]`."""
    kw: dict = {}
    for line in lines:
        r = parse_line(line)
        if r.kind != "feedback":
            continue
        if r.name == "VER":
            kw["version"] = r.text
        elif r.name == "OPT":
            vals = r.text.split(",")
            kw["options"] = vals[0]
            if len(vals) >= 3 and vals[1].isdigit() and vals[2].isdigit():
                kw["planner_blocks"], kw["rx_buffer"] = int(vals[1]), int(vals[2])
        elif r.name == "AXS":
            _, _, letters = r.text.partition(":")
            kw["axes"] = letters
        elif r.name == "FIRMWARE":
            kw["firmware"] = r.text
    return BuildInfo(**kw)


def parse_settings(lines: list[str]) -> dict[int, str]:
    """`$N=value` lines -> {N: value text}; other lines ignored."""
    out: dict[int, str] = {}
    for line in lines:
        r = parse_line(line)
        if r.kind == "setting":
            out[r.code] = r.text
    return out


def fmt(value: float, decimals: int = 3) -> str:
    """A G-code number: fixed decimals, no exponent, no '-0.000'."""
    text = f"{value:.{decimals}f}"
    return "0." + "0" * decimals if float(text) == 0 else text


def feed_for_move(delta: dict[str, float], max_rate: dict[str, float],
                  rate_fraction: float = 1.0) -> tuple[float, float]:
    """(F over the combined vector in units/min, duration in min) for a straight move.

    GRBL's F is the speed along the vector of ALL axis words, degrees included. Choose the
    duration T so the most-constrained axis runs at `rate_fraction` of its max rate:
    T = max_i |d_i| / (f r_i); then F = |d| / T and every axis speed |d_i| / T <= f r_i.
    """
    t_min = max((abs(d) / (rate_fraction * max_rate[k]) for k, d in delta.items()), default=0.0)
    length = math.sqrt(sum(d * d for d in delta.values()))
    if t_min <= 0 or length <= 0:
        return 0.0, 0.0
    return length / t_min, t_min


def format_move(targets: dict[str, float], feed: float, *, line_number: int | None = None,
                inverse_time_min: float | None = None, decimals: int = 3) -> str:
    """`N.. G21 G90 G94 G1 X.. Y.. A.. B.. F..` (self-contained: every mode word given).

    targets: axis letter -> absolute work coordinate. With `inverse_time_min` (G93) the F word
    is 1 / duration in minutes instead of the vector feed.
    """
    words = [f"N{line_number}"] if line_number is not None else []
    words += ["G21", "G90", "G93" if inverse_time_min else "G94", "G1"]
    words += [f"{letter}{fmt(v, decimals)}" for letter, v in targets.items()]
    f = 1.0 / inverse_time_min if inverse_time_min else feed
    words.append(f"F{fmt(f, 3)}")
    return " ".join(words)


def format_jog(deltas: dict[str, float], feed: float, decimals: int = 3) -> str:
    """`$J=G91 G21 X.. F..`: incremental jog; F required and not modal (jogging.md)."""
    words = ["$J=G91", "G21"] + [f"{k}{fmt(v, decimals)}" for k, v in deltas.items()]
    return " ".join(words + [f"F{fmt(feed, 3)}"])
