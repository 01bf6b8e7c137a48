"""End to end on the digital twin: run -> recording -> replay -> analyze, and the CLI."""

import json
from dataclasses import replace

import numpy as np
import pytest
from typer.testing import CliRunner

from navigator.app import RunConfig, run_navigation
from navigator.cli import build_app
from navigator.loop import STOP_REASONS, LoopLimits
from navigator.recording import Recording, read_image
from navigator.replay import replay
from navigator.twin.rig import TwinSettings
from navigator.viz import rrd_entity_paths


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    """A short closed-loop run on the classic phantom (30 commands), recorded. Alignments
    onto the planned wall are allowed in the aorta too (align_radius_mm), where the wire
    rides the arch's outer wall and the planned contacts its inner one (about 4.5 mm off),
    so the run aligns on any machine (which other decisions 30 commands reach differs
    between machines: the phantom's mesh does, at its last float bits)."""
    rec = tmp_path_factory.mktemp("runs") / "classic-rcca"
    cfg = RunConfig(anatomy="classic", target="rcca", record=rec, seed=0,
                    twin=TwinSettings(losses="realistic", speedup=200.0),
                    limits=replace(LoopLimits(), max_steps=30, align_radius_mm=30.0))
    return run_navigation(cfg), rec


def test_twin_run_stops_with_a_known_reason_and_holds_the_robot(short_run):
    res, rec = short_run
    assert res.outcome.stop in STOP_REASONS
    assert res.outcome.decisions, "the loop took no decision"
    events = Recording.open(rec).events()
    states = [e for e in events if e.get("type") == "state"]
    assert states[-1]["state"] in ("held", "goal")
    if res.outcome.stop != "goal":
        assert states[-1]["state"] == "held" and states[-1]["reason"]


def test_twin_run_records_frames_truth_commands_and_a_rerun_log(short_run):
    res, rec = short_run
    r = Recording.open(rec)
    frames = list(r.frames())
    assert len(frames) == res.frames > 0
    assert frames[0][2].shape == (1024, 1024)
    fev = r.events("frame")
    assert all("truth" in e and len(e["truth"]["guidewire_tip"]) == 3 for e in fev)
    cmds = [e for e in r.events() if e.get("type") == "command"]
    ids = [c["move_id"] for c in cmds]
    assert len(ids) == len(set(ids)), "a motion was sent twice"
    assert r.session["plan"]["steps"] and r.session["anatomy"]["sha256"]
    assert (rec / "run.rrd").stat().st_size > 1000


def test_twin_ground_truth_never_reaches_the_controller(short_run):
    """Decisions are taken from perception: the recorded observed tips differ from the
    true tips by the perception error, not zero."""
    res, rec = short_run
    r = Recording.open(rec)
    truth = {e["index"]: np.array(e["truth"]["tip_px"]) for e in r.events("frame")}
    obs = [(e["frame_index"], np.array(e["tip_px"])) for e in r.events()
           if e.get("type") == "decision" and e.get("tip_px")]
    assert obs
    diffs = [np.linalg.norm(truth[i] - p) for i, p in obs if i in truth]
    assert max(diffs) > 0.0


def test_the_twins_second_plane_looks_when_the_steps_run_out_and_triangulates_the_tip(
        short_run):
    """The run's 30 commands are used up short of the goal: the biplane's second plane is
    asked, and the tip triangulated from both planes (their registration pinned by the
    landmarks in both) lies near the twin's true tip, seen in a fresh frame of the main
    plane and the first of plane B's own. The session records plane B."""
    res, rec = short_run
    r = Recording.open(rec)
    looks = [e for e in r.events() if e.get("type") == "second_view"]
    assert res.outcome.stop == "steps_exhausted" and [e["why"] for e in looks] == ["end"]
    look = looks[0]
    assert look["found"] and look["plane_b_frame"] == 0 and look["gap_mm"] < 3.0
    assert look["frame_index"] == r.events("frame")[-1]["index"]
    err = np.linalg.norm(np.subtract(look["tip_mm"], look["true_tip_mm"]))
    assert err < 2.0
    assert look["verdict"] == "not_goal" and look["goal_distance_mm"] > 20.0
    assert r.session["plane_b"]["registration"]["method"] == "biplane"
    assert r.session["plane_b"]["carm"]["primary_deg"] == -45.0
    recorded_b = r.plane_b_frames()  # the frame plane B judged, kept losslessly
    assert list(recorded_b) == [0] and recorded_b[0].timestamp == pytest.approx(
        r.frame_events()[look["frame_index"]]["t"])
    assert read_image(recorded_b[0].path).shape == (1024, 1024)
    assert {"/fluoro_b/image", "/fluoro_b/tip"} <= rrd_entity_paths(rec / "run.rrd")


def _copy_run(rec, to):
    import shutil

    shutil.copytree(rec, to)
    return to


def test_replay_rederives_the_second_planes_look_from_its_recorded_frame(short_run, tmp_path):
    """Replay segments plane B's recorded frame again and triangulates it with the main
    plane's tip found again: the look agrees with the recorded one. A blanked plane-B frame
    (no wire in it) makes the replayed look differ, and the CLI says so and fails; a
    truncated one is reported unreadable and the recorded look is used, the decisions
    still agreeing."""
    import cv2

    _res, rec = short_run
    rep = replay(rec)
    assert rep["second_plane"] == {"looks": 1, "rederived": 1, "agree": 1, "differences": [],
                                   "unread": []}
    blank = _copy_run(rec, tmp_path / "blank")
    path = Recording.open(blank).plane_b_frames()[0].path
    img = read_image(path)
    cv2.imwrite(str(path), np.full_like(img, int(np.median(img))))
    rep = replay(blank)
    [d] = rep["second_plane"]["differences"]
    assert (d["why"], d["recorded"], d["replayed"], d["tip_moved_mm"]) == (
        "end", "not_goal", "unsure", None)
    out = CliRunner().invoke(build_app(), ["replay", str(blank)])
    assert out.exit_code == 1 and "recorded not_goal -> replayed unsure" in out.output
    torn = _copy_run(rec, tmp_path / "torn")
    path = Recording.open(torn).plane_b_frames()[0].path
    path.write_bytes(path.read_bytes()[:200])
    rep = replay(torn)
    b = rep["second_plane"]
    assert b["rederived"] == 0 and "plane B frame 0" in b["unread"][0]
    assert rep["differences"] == []


def test_the_second_plane_brings_a_tip_left_short_of_the_goal_on_and_replay_agrees(
        tmp_path, monkeypatch):
    """The classic RCCA plan cut 3 steps short: when its steps run out, the second plane
    triangulates the tip short of the goal along the route and the last step is sent again
    further (decisions marked end_look), each by 0.6 of the recorded triangulated lag;
    the tip ends nearer the goal than the first look found it. Replay, which takes every
    look again on plane B's recorded frames, agrees on every look and decision."""
    import navigator.app as app
    from navigator.loop import goal_lag_correction_mm

    whole = app.execution_plan

    def cut(*args, **kwargs):
        d = whole(*args, **kwargs)
        d["nodes"], d["steps"] = d["nodes"][:-3], d["steps"][:-3]
        return d

    monkeypatch.setattr(app, "execution_plan", cut)
    rec = tmp_path / "classic-rcca-cut"
    cfg = RunConfig(anatomy="classic", target="rcca", record=rec, seed=0,
                    twin=TwinSettings(losses="realistic", speedup=200.0),
                    limits=replace(LoopLimits(), max_steps=120))
    run_navigation(cfg)
    r = Recording.open(rec)
    events = r.events()
    looks = {e["frame_index"]: e for e in events if e.get("type") == "second_view"}
    ends = [e for e in events if e.get("end_look")]
    assert ends, "the steps should run out short of the goal"
    plans = {0: r.session["plan"], **{e["plan_id"]: e["plan"] for e in r.events("plan")}}
    plan_of = {e["index"]: e.get("plan_id", 0) for e in r.events("frame")}
    for e in ends:
        look = looks[e["frame_index"]]
        route = np.array([n["centre"] for n in plans[plan_of[e["frame_index"]]]["nodes"]])
        assert look["why"] == "end" and look["verdict"] != "goal"
        push, lag = goal_lag_correction_mm(look, route, LoopLimits())
        assert lag > 1.0 and e["decision"]["shortfall_mm"] == pytest.approx(push)
    found = [e for e in looks.values() if e.get("goal_distance_mm") is not None]
    assert found[-1]["goal_distance_mm"] < found[0]["goal_distance_mm"]
    rep = replay(rec)
    assert rep["decisions"] > 0 and rep["differences"] == []
    b = rep["second_plane"]
    n = sum(e.get("type") == "second_view" for e in events)
    assert b["looks"] == n and b["rederived"] == b["agree"] == n


def test_replay_reproduces_the_recorded_decisions(short_run):
    _res, rec = short_run
    aligns = [e for e in Recording.open(rec).events() if e.get("type") == "align"]
    assert aligns, "the run should turn the tools onto the planned wall at least once"
    rep = replay(rec)
    assert rep["decisions"] > 0
    assert rep["differences"] == [] and rep["agree"] == rep["decisions"]


def test_replay_reports_a_decision_that_differs(short_run, tmp_path):
    """Tamper with one recorded decision: replay must point at it."""
    import shutil

    _res, rec = short_run
    copy = tmp_path / "tampered"
    shutil.copytree(rec, copy)
    lines = (copy / "events.jsonl").read_text().splitlines()
    for i, line in enumerate(lines):
        ev = json.loads(line)
        if ev.get("type") == "decision" and ev.get("observable", True) and ev.get("tip_px"):
            ev["decision"]["kind"] = "hold"
            lines[i] = json.dumps(ev)
            break
    (copy / "events.jsonl").write_text("\n".join(lines) + "\n")
    rep = replay(copy)
    assert len(rep["differences"]) == 1 and rep["differences"][0]["recorded"] == "hold"


def test_twin_mechanics_replayed_from_a_recording_match_its_ground_truth(short_run):
    """Replayed where the run solved them (start axes, then the last target before each
    frame looked at, rounded as the driver sends it), the tools land on the recorded true
    tips to float precision: what-if runs can start from any recorded state."""
    from navigator.twin.whatif import replay_mechanics

    _res, rec = short_run
    r = Recording.open(rec)
    truth = r.frame_events()
    _mech, last, _pre, frames = replay_mechanics(rec)
    assert len(frames) >= 10
    for i, sh in frames.items():
        t = truth[i]["truth"]
        assert np.linalg.norm(np.asarray(t["guidewire_tip"]) - sh.guidewire_tip) < 1e-3
        assert np.linalg.norm(np.asarray(t["catheter_tip"]) - sh.catheter_tip) < 1e-3
    # stopped before the fifth command: the fourth is the last target solved
    cmds = [e for e in r.events() if e.get("type") == "command"]
    _m, last4, _p, f4 = replay_mechanics(rec, until=lambda e: e == cmds[4])
    assert last4 == cmds[3]["axes"] and len(f4) < len(frames)


def test_only_a_twin_recording_can_have_its_mechanics_replayed(short_run, tmp_path):
    import shutil

    from navigator.errors import InputError
    from navigator.twin.whatif import replay_mechanics

    _res, rec = short_run
    copy = tmp_path / "video"
    shutil.copytree(rec, copy)
    s = json.loads((copy / "session.json").read_text())
    s["configuration"]["source"] = "video:run.mkv"
    (copy / "session.json").write_text(json.dumps(s))
    with pytest.raises(InputError, match="digital twin"):
        replay_mechanics(copy)


def test_analyze_command_reports_tracking_error_on_the_run(short_run, tmp_path):
    _res, rec = short_run
    out = tmp_path / "analysis"
    result = CliRunner().invoke(build_app(), ["analyze", str(rec), "--out", str(out), "--json"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.output[result.output.index("{"):])
    assert data["pooled"]["recordings"] == 1
    assert (out / "tracking_error.png").exists()


def test_source_sim_without_robot_sim_is_refused_clearly():
    result = CliRunner().invoke(build_app(), ["run", "classic", "--target", "rcca",
                                              "--source", "sim", "--robot", "none"])
    assert result.exit_code != 0
    assert "needs --robot sim" in str(result.exception) + result.output


def test_twin_runs_are_deterministic_whatever_the_machine_speed():
    """The twin's clock advances one frame period per frame, so the same run takes the same
    decisions and sends the same commands even when this machine is slower or busier."""
    cfg = RunConfig(anatomy="classic", target="rcca", seed=1,
                    twin=TwinSettings(losses="realistic", speedup=200.0),
                    limits=replace(LoopLimits(), max_steps=8))
    a, b = run_navigation(cfg), run_navigation(cfg)
    assert a.outcome.decisions == b.outcome.decisions
    assert a.outcome.commands == b.outcome.commands and a.frames == b.frames


def test_a_spliced_plan_is_recorded_and_replayed_as_the_loop_used_it(tmp_path, monkeypatch):
    """Bovine LCCA without retries replans within a few commands; a new plan keeps the old
    route behind it (`splice_plan`): the recording holds the plan the loop used, so replay
    agrees on every decision, every frame names a plan the recording has (a failed replan,
    here every one after the first that succeeds, leaves the plan in force) and the
    analysis judges its nodes against it. Replans are bounded by iterations, not wall time.
    Which seed's first new plan keeps old steps differs between machines, as the twin's runs
    do: the first of three seeds with one is checked."""
    import navigator.app as app
    from navigator.analysis.tracking_error import analyze_recording

    make_plan, found = app.make_plan, []

    def one_new_plan_only(anatomy, target, seed, start_point=None, *args, **kwargs):
        if start_point is None:
            return make_plan(anatomy, target, seed, start_point, *args, **kwargs)
        if any(p.success for p in found):
            raise app.InputError("no second new plan in this test")
        found.append(make_plan(anatomy, target, seed, start_point, *args, **kwargs))
        return found[-1]

    monkeypatch.setattr(app, "make_plan", one_new_plan_only)
    for seed in (2, 1, 3):
        found.clear()
        rec = tmp_path / f"bovine-lcca-{seed}"
        cfg = RunConfig(anatomy="bovine", target="lcca", record=rec, seed=seed,
                        twin=TwinSettings(losses="realistic", speedup=200.0),
                        limits=replace(LoopLimits(), max_steps=40, max_retries=0),
                        replan_budget_s=None)
        res = run_navigation(cfg)
        r = Recording.open(rec)
        spliced = [e for e in r.events("plan") if e["spliced_steps"] > 0]
        if spliced:
            break
    assert spliced, "one of the runs should replan with the tip's route behind it"
    plans = {0: r.session["plan"], **{e["plan_id"]: e["plan"] for e in r.events("plan")}}
    keep, plan = spliced[0]["spliced_steps"], spliced[0]["plan"]
    assert plan["steps"][keep]["primitive"] == "bridge"
    assert len(plan["nodes"]) == len(plan["steps"]) + 1
    assert len(plans) == 2 and res.outcome.replans > 1  # a replan failed too
    assert {e["plan_id"] for e in r.events("frame")} <= set(plans)
    rep = replay(rec)
    assert rep["decisions"] > 0 and rep["differences"] == []
    analysis = analyze_recording(r)
    assert {n.plan_id for n in analysis.nodes} - {0}


def test_a_retry_grid_branches_off_the_recorded_state_and_reports_where_the_tip_ends(
        short_run):
    """From the state before a recorded command: no pull-back, turn or advance leaves the
    true tip where the recording has it; a 10 mm pull-back brings it back; each cell says
    which vessel the tip ends in and how far from the goal. A move that is not there is a
    clear error; the CLI prints the table."""
    from navigator.errors import InputError
    from navigator.twin.whatif import retry_grid

    _res, rec = short_run
    r = Recording.open(rec)
    move = [e for e in r.events() if e.get("type") == "command"][6]
    g = retry_grid(rec, move["move_id"], [0.0, 10.0], [0.0, 90.0], advance_mm=0.0)
    from navigator.loop import LOOK_EVENTS

    seen = [e["frame_index"] for e in r.events() if e.get("type") in LOOK_EVENTS
            and e.get("frame_index", -1) >= 0 and e["seq"] < move["seq"]][-1]
    truth = r.frame_events()[seen]["truth"]["guidewire_tip"]  # the tools as last looked at
    assert np.linalg.norm(np.subtract(g["at"]["tip_mm"], truth)) < 1e-3
    cells = {(c["back_mm"], c["roll_deg"]): c for c in g["rows"]}
    assert np.linalg.norm(np.subtract(cells[0.0, 0.0]["tip_mm"], g["at"]["tip_mm"])) < 1e-3
    start = np.asarray(r.session["plan"]["start_point"])
    assert (np.linalg.norm(np.subtract(cells[10.0, 0.0]["tip_mm"], start))
            < np.linalg.norm(np.subtract(g["at"]["tip_mm"], start)) - 5.0)
    assert all(c["vessel"] and c["goal_distance_mm"] > 0 for c in g["rows"])
    with pytest.raises(InputError, match="no command whose move_id starts with 'nowhere'"):
        retry_grid(rec, "nowhere", [0.0], [0.0])
    out = CliRunner().invoke(build_app(), ["whatif", str(rec), "--at", move["move_id"],
                                           "--back", "0,10", "--rolls", "0:90:90",
                                           "--advance", "5"])
    assert out.exit_code == 0, out.output
    assert "roll deg" in out.output and len(out.output.strip().splitlines()) == 4
    bad = CliRunner().invoke(build_app(), ["whatif", str(rec), "--at", "plan0", "--rolls", "a:b"])
    assert bad.exit_code != 0 and "start:stop:step" in str(bad.exception) + bad.output


def test_the_vessel_of_a_point_on_a_mesh_follows_its_branch_polylines(tmp_path):
    """On a mesh (not a phantom by name) the branch labels' polylines tell the vessel: a
    point on the BCA's centreline is in the BCA that far along it; the aortic root is in
    none of the branches. On a phantom the phantom's own vessels answer."""
    from navigator.anatomy import load, save
    from navigator.twin.whatif import vessel_of

    classic = load("classic")
    mesh = load(str(save(classic, tmp_path / "classic.stl")[0]))
    bca = np.asarray(mesh.landmarks["BCA"], float)
    mid = 0.5 * (bca[3] + bca[4])
    arc = np.sum(np.linalg.norm(np.diff(bca[:4], axis=0), axis=1)) + 0.5 * np.linalg.norm(
        bca[4] - bca[3])
    name, depth = vessel_of(mesh, mid)
    assert name == "BCA" and depth == pytest.approx(arc, abs=0.5)
    root = np.asarray(mesh.landmarks["ascending_aorta"], float)[0]
    assert vessel_of(mesh, root)[0] == "aorta"
    assert vessel_of(classic, mid)[0] == "BCA"
