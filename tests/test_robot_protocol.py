"""Parser and G-code formatting of the grblHAL dialect, including property-based fuzzing."""

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from navigator.robot import protocol as P

SUBSTATE_EXAMPLES = ["Idle", "Run", "Run:1", "Run:2", "Hold:0", "Hold:1", "Jog", "Alarm",
                     "Alarm:3", "Door:0", "Door:1", "Door:2", "Door:3", "Check", "Home",
                     "Sleep", "Tool"]


@pytest.mark.parametrize("head", SUBSTATE_EXAMPLES)
def test_status_parser_reads_every_state_and_substate(head):
    r = P.parse_status(f"<{head}|MPos:1.000,2.000,3.000>")
    state, _, sub = head.partition(":")
    assert r.state == state
    assert r.substate == (int(sub) if sub else None)


def test_status_parser_decodes_known_fields_and_keeps_unknown_ones():
    line = ("<Run|MPos:1.500,-2.000,0.000,90.000,-30.000|Bf:34,1000|Ln:7|FS:480,0,0|Pn:PXA"
            "|WCO:0.500,0.000,0.000,0.000,0.000|Ov:100,90,100|A:SF|H:1,7|FW:grblHAL|SP1:0,,>")
    r = P.parse_status(line)
    assert r.mpos == (1.5, -2.0, 0.0, 90.0, -30.0)
    assert (r.buffer_blocks, r.buffer_bytes, r.line_number) == (34, 1000, 7)
    assert (r.feed, r.spindle, r.pins, r.overrides, r.accessories) == (480, 0, "PXA",
                                                                       (100, 90, 100), "SF")
    assert r.wco == (0.5, 0, 0, 0, 0)
    assert r.fields["H"] == "1,7" and r.fields["FW"] == "grblHAL" and r.fields["SP1"] == "0,,"


def test_machine_position_is_wpos_plus_wco_when_only_wpos_is_reported():
    r = P.parse_status("<Idle|WPos:1.000,2.000|F:0>")
    assert r.mpos is None and r.feed == 0
    assert r.machine(None) is None
    assert r.machine((10.0, 20.0)) == (11.0, 22.0)
    r2 = P.parse_status("<Idle|WPos:1.000,2.000|WCO:1.000,1.000>")
    assert r2.machine(None) == (2.0, 3.0)


@pytest.mark.parametrize("bad", ["<Bogus|MPos:0,0,0>", "<Idle|Bf:1,2>", "<Idle|MPos:a,b>",
                                 "Idle|MPos:0>", "<Idle|MPos:0,0|WCO:0>", "<Idle|MPos:nan>",
                                 "<Hold:x|MPos:0>", "<Idle|MPos:0||>"])
def test_status_parser_rejects_broken_reports_with_parse_error(bad):
    with pytest.raises(P.ParseError):
        P.parse_status(bad)


@pytest.mark.parametrize("line,kind,code", [
    ("ok", "ok", None), ("error:20", "error", 20), ("ALARM:2", "alarm", 2),
    ("[MSG:Reset to continue]", "message", None), ("[GC:G0 G54 G17 G21 G90 G94 M5]", "feedback", None),
    ("Grbl 1.1h ['$' for help]", "banner", None), ("GrblHAL 1.1f ['$' or '$HELP' for help]", "banner", None),
    ("$110=600.000", "setting", 110), (">G54:ok", "startup", None), ("o#", "unknown", None),
    ("error:x", "unknown", None), ("<Idle|MPos:0,0", "unknown", None)])
def test_line_classifier_names_every_message_type(line, kind, code):
    r = P.parse_line(line)
    assert r.kind == kind
    assert r.code == code


def test_build_info_gives_axes_rx_buffer_and_planner_size():
    info = P.parse_build_info(["[VER:1.1f.20251201:]", "[OPT:VNMSL,35,1024,5,0]",
                               "[AXS:5:XYZAB]", "[FIRMWARE:grblHAL]"])
    assert (info.axes, info.rx_buffer, info.planner_blocks, info.firmware) == (
        "XYZAB", 1024, 35, "grblHAL")
    classic = P.parse_build_info(["[VER:1.1h.20190830:]", "[OPT:V,15,128]"])
    assert classic.axes == "" and classic.rx_buffer == 128


def test_settings_parser_reads_numbered_values():
    assert P.parse_settings(["$100=400.000", "[MSG:x]", "$376=24", "ok"]) == {100: "400.000",
                                                                            376: "24"}


def test_number_format_never_prints_negative_zero_or_exponent():
    assert P.fmt(-0.0001) == "0.000"
    assert P.fmt(1e-12) == "0.000"
    assert P.fmt(123456.7891) == "123456.789"
    assert "e" not in P.fmt(1e7)


def test_move_line_is_self_contained_and_inverse_time_uses_reciprocal_minutes():
    line = P.format_move({"X": 1, "A": 2}, 100, line_number=5)
    assert line == "N5 G21 G90 G94 G1 X1.000 A2.000 F100.000"
    assert P.format_move({"X": 1}, 0, inverse_time_min=0.5).endswith("G93 G1 X1.000 F2.000")


@settings(max_examples=200, deadline=None)
@given(st.dictionaries(st.sampled_from("XYAB"), st.floats(-500, 500).filter(lambda v: abs(v) > 1e-3),
                       min_size=1),
       st.floats(0.1, 1.0))
def test_feed_keeps_every_axis_within_its_own_rate_degrees_included(delta, fraction):
    rates = {"X": 600.0, "Y": 300.0, "A": 7200.0, "B": 3600.0}
    feed, t_min = P.feed_for_move(delta, rates, fraction)
    length = math.sqrt(sum(d * d for d in delta.values()))
    assert t_min > 0
    for k, d in delta.items():
        axis_speed = feed * abs(d) / length  # each axis' share of the vector feed
        assert axis_speed <= fraction * rates[k] * (1 + 1e-9)
    assert max(abs(d) / rates[k] for k, d in delta.items()) / fraction == pytest.approx(t_min)


_num = st.floats(-10000, 10000, allow_nan=False).map(lambda v: round(v, 3))


@st.composite
def status_lines(draw):
    state = draw(st.sampled_from(P.STATES))
    sub = draw(st.one_of(st.none(), st.integers(0, 20)))
    n = draw(st.integers(1, 6))
    pos = draw(st.lists(_num, min_size=n, max_size=n))
    which = draw(st.sampled_from(["MPos", "WPos"]))
    optional = {
        "Bf": f"{draw(st.integers(0, 64))},{draw(st.integers(0, 2048))}",
        "FS": f"{draw(st.integers(0, 9000))},{draw(st.integers(0, 24000))}",
        "Ln": str(draw(st.integers(1, 9_999_999))),
        "WCO": ",".join(f"{v:.3f}" for v in draw(st.lists(_num, min_size=n, max_size=n))),
        "Ov": f"{draw(st.integers(10, 200))},{draw(st.integers(25, 100))},100",
        "Pn": draw(st.text("XYZABPDHRSTO", min_size=1, max_size=5)),
        "ZZ": draw(st.text("abc,0123", max_size=6)),
    }
    keys = draw(st.lists(st.sampled_from(sorted(optional)), unique=True))
    parts = [state + (f":{sub}" if sub is not None else ""),
             f"{which}:" + ",".join(f"{v:.3f}" for v in pos)] + [f"{k}:{optional[k]}" for k in keys]
    return "<" + "|".join(parts) + ">", state, sub, which, tuple(pos), {k: optional[k] for k in keys}


@settings(max_examples=300, deadline=None)
@given(status_lines())
def test_status_reports_round_trip_for_any_field_order_and_subset(case):
    line, state, sub, which, pos, extra = case
    r = P.parse_status(line)
    assert (r.state, r.substate) == (state, sub)
    assert (r.mpos if which == "MPos" else r.wpos) == pytest.approx(pos)
    for k, v in extra.items():
        assert r.fields[k] == v
    assert P.parse_line(line).kind == "status"


@settings(max_examples=500, deadline=None)
@given(st.text(max_size=80))
def test_any_line_is_classified_without_raising(text):
    r = P.parse_line(text)
    assert r.kind in ("ok", "error", "alarm", "status", "message", "feedback", "banner",
                      "setting", "startup", "unknown")
    if text.strip().startswith("<"):
        try:
            P.parse_status(text)
        except P.ParseError:
            assert r.kind == "unknown"


@settings(max_examples=200, deadline=None)
@given(status_lines(), st.integers(0, 200), st.characters())
def test_a_corrupted_status_report_is_either_parsed_or_flagged_never_crashes(case, i, ch):
    line = case[0]
    i = i % len(line)
    r = P.parse_line(line[:i] + ch + line[i + 1:])
    assert r.kind in ("status", "unknown", "banner", "feedback", "message", "ok", "error",
                      "alarm", "setting", "startup")
