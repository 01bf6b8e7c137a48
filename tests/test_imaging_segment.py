"""Guidewire segmentation on rendered frames: accuracy, catheter separation, no false alarms."""

import numpy as np
import pytest

from navigator.imaging import scenes
from navigator.imaging.carm import load_carm
from navigator.imaging.render import FluoroRenderer
from navigator.imaging.segment import AT_BORDER, CATHETER_ONLY, segment_wire

WIRE_014, WIRE_035, CATH_5F, CATH_6F = 0.1778, 0.4445, 0.8333, 1.0


@pytest.fixture(scope="module")
def classic():
    from navigator.anatomy.phantoms import build_phantom

    an = build_phantom("classic", 2000)
    carm = load_carm().centred_on(scenes.view_points(an))
    return an, carm, FluoroRenderer(an, carm)


def _err_mm(det, truth, carm):
    return float(np.linalg.norm(det.tip_px - truth.tip_px)) * carm.mm_per_px_at_isocentre


@pytest.mark.parametrize("target,insertion,noise,roadmap,radii,check_catheter", [
    ("LCCA", 300, "low", False, (WIRE_014, CATH_5F), True),
    ("LCCA", 250, "medium", True, (WIRE_014, CATH_5F), True),
    ("RCCA", 330, "high", False, (WIRE_035, CATH_6F), False),
    ("RCCA", 280, "medium", True, (WIRE_035, CATH_6F), False),
])
def test_tip_is_found_within_half_a_millimetre_in_the_classic_arch(classic, target, insertion, noise, roadmap,
                                                                    radii, check_catheter):
    an, carm, rend = classic
    path = scenes.phantom_wire_path("classic", target)
    pose = scenes.tool_pose(path, insertion, gap_mm=25.0, roll_deg=40.0)
    img, truth = rend.render(pose.guidewire, pose.catheter, *radii, roadmap=roadmap, noise=noise, seed=7)
    assert truth.tip_visible
    det = segment_wire(img, carm.mm_per_px_at_isocentre)
    assert det.found, det.reason
    assert _err_mm(det, truth, carm) < 0.5
    # the wire is separated from the catheter: the base of the detected wire is near the
    # catheter tip (0.014" in 5 F; within 6 mm: the wire's radio-opaque 30 mm, where it is still
    # inside the catheter, can read as wire; with a 0.035" wire the tip is not always localised)
    if check_catheter:
        assert np.linalg.norm(det.catheter_tip_px - truth.catheter_tip_px) * carm.mm_per_px_at_isocentre < 6.0
    # the centerline runs along the truth, base to tip
    from navigator.imaging.bench import polyline_distance

    assert polyline_distance(det.centerline_px, truth.centerline_px).mean() < 1.0
    assert np.linalg.norm(det.centerline_px[-1] - det.tip_px) < 1e-9


def test_wire_retracted_into_the_catheter_is_not_found(classic):
    an, carm, rend = classic
    path = scenes.phantom_wire_path("classic", "LCCA")
    pose = scenes.tool_pose(path, 280, gap_mm=-5.0)
    for noise, roadmap in (("low", False), ("medium", True)):
        img, _ = rend.render(pose.guidewire, pose.catheter, WIRE_014, CATH_5F, roadmap=roadmap, noise=noise, seed=2)
        det = segment_wire(img, carm.mm_per_px_at_isocentre)
        assert not det.found and "catheter" in det.reason


@pytest.mark.parametrize("noise,roadmap", [("low", False), ("high", False), ("medium", True), ("high", True)])
def test_frames_without_tools_give_no_detection(classic, noise, roadmap):
    an, carm, rend = classic
    img, _ = rend.render(None, None, WIRE_014, CATH_5F, roadmap=roadmap, noise=noise, seed=11)
    det = segment_wire(img, carm.mm_per_px_at_isocentre)
    assert not det.found and det.reason
    assert np.isnan(det.tip_px).all()


def test_pure_noise_and_flat_images_give_no_detection():
    rng = np.random.default_rng(0)
    assert not segment_wire(rng.normal(120, 8, (300, 400)).clip(0, 255).astype(np.uint8)).found
    assert not segment_wire(np.full((256, 256), 90, np.uint8)).found


def test_colour_16bit_and_odd_sized_inputs_give_the_same_tip(classic):
    import cv2

    an, carm, rend = classic
    path = scenes.phantom_wire_path("classic", "RCCA")
    pose = scenes.tool_pose(path, 310, gap_mm=30.0)
    img16, truth = rend.render(pose.guidewire, pose.catheter, WIRE_014, CATH_5F, noise="low", seed=1, bits=16)
    mmpp = carm.mm_per_px_at_isocentre
    d16 = segment_wire(img16, mmpp)
    dcol = segment_wire(cv2.cvtColor((img16 >> 8).astype(np.uint8), cv2.COLOR_GRAY2BGR), mmpp)
    assert d16.found and dcol.found
    assert np.linalg.norm(d16.tip_px - dcol.tip_px) < 0.5
    # a crop (odd size, tip not centred) keeps the tip where it is in crop coordinates
    crop = img16[101:901, 57:1000]
    dc = segment_wire(crop, mmpp)
    assert dc.found and np.linalg.norm(dc.tip_px + [57, 101] - truth.tip_px) * mmpp < 0.5


def test_prior_tip_picks_the_tip_end_when_no_catheter_is_visible():
    # a straight wire across a plain field with both ends away from the border
    carm = load_carm()
    rend = FluoroRenderer(None, carm)
    wire = scenes.resample(np.array([[-40.0, 0, -10], [40.0, 0, 10]]), 1.0)
    img, truth = rend.render(wire, None, WIRE_035, CATH_5F, noise="low", seed=0)
    for end in (0, -1):
        prior = truth.centerline_px[end] + [2.0, -1.0]
        det = segment_wire(img, carm.mm_per_px_at_isocentre, prior_tip_px=prior)
        assert det.found
        assert np.linalg.norm(det.tip_px - truth.centerline_px[end]) < 3.0


def _hooked_wire(catheter, carm, straight_mm, bend_r_mm, bend_deg, phi_deg):
    """(N, 3) guidewire: the catheter's centreline, `straight_mm` straight beyond its tip, then a
    hook (arc of radius bend_r_mm through bend_deg) bending phi_deg away from the beam axis
    (0: fully along the beam, so the hook is foreshortened in the image)."""
    t = catheter[-1] - catheter[-4]
    t /= np.linalg.norm(t)
    ed = carm.basis[2] - (carm.basis[2] @ t) * t
    ed /= np.linalg.norm(ed)
    ph = np.radians(phi_deg)
    bend = np.cos(ph) * ed + np.sin(ph) * np.cross(t, ed)
    s = np.arange(0.5, straight_mm + 1e-9, 0.5)
    th = np.radians(np.arange(3.0, bend_deg + 1e-9, 3.0))
    base = catheter[-1] + straight_mm * t
    arc = base + bend_r_mm * (np.sin(th)[:, None] * t + (1 - np.cos(th))[:, None] * bend)
    return np.vstack([catheter, catheter[-1] + s[:, None] * t, arc])


@pytest.mark.parametrize("phi_deg", [-40.0, 5.0, 40.0])
def test_hooked_tip_beyond_the_catheter_bending_partly_along_the_beam_is_found(classic, phi_deg):
    # ~10 mm of wire beyond the catheter (4 mm straight + a 3.5 mm-radius 100 deg hook), 8-9 mm
    # long in the image; the foreshortened hook reads catheter-wide over part of the wire
    from navigator.imaging.render import render_frame

    an, carm, _ = classic
    pose = scenes.tool_pose(scenes.phantom_wire_path("classic", "LCCA"), 260, gap_mm=0.0)
    gw = _hooked_wire(pose.catheter, carm, 4.0, 3.5, 100.0, phi_deg)
    img, truth = render_frame(an, carm, gw, pose.catheter, WIRE_014, CATH_5F, noise="medium", seed=3)
    assert truth.tip_visible
    det = segment_wire(img, carm.mm_per_px_at_isocentre)
    assert det.found, det.reason
    assert _err_mm(det, truth, carm) < 0.5


def _at_px(carm, px):
    """World point (mm) on the isocentre plane that projects to pixel px (col, row)."""
    o, d = carm.pixel_ray(np.asarray(px, dtype=np.float64))
    e_d = carm.basis[2]
    return o + ((np.asarray(carm.isocentre_mm) - o) @ e_d) / (d @ e_d) * d


def _vertical_tool(carm, tip_row, cath_row=600.0, col=500.0):
    wire = scenes.resample(np.array([_at_px(carm, (col, 1100.0)), _at_px(carm, (col, tip_row))]), 0.5)
    cath = scenes.resample(np.array([_at_px(carm, (col, 1100.0)), _at_px(carm, (col, cath_row))]), 0.5)
    return wire, cath


@pytest.mark.parametrize("tip_row", [12.0, 16.0])
def test_tip_a_few_pixels_inside_the_image_border_is_found_when_the_wire_visibly_ends(tip_row):
    carm = load_carm()
    rend = FluoroRenderer(None, carm)
    wire, cath = _vertical_tool(carm, tip_row)
    img, truth = rend.render(wire, cath, WIRE_035, CATH_6F, noise="low", seed=4)
    assert truth.tip_visible and truth.tip_px[1] < 18.0
    det = segment_wire(img, carm.mm_per_px_at_isocentre)
    assert det.found, det.reason
    assert _err_mm(det, truth, carm) < 0.5


def test_wire_running_out_of_the_image_gives_no_tip_at_the_border():
    carm = load_carm()
    rend = FluoroRenderer(None, carm)
    wire, cath = _vertical_tool(carm, -60.0)
    img, truth = rend.render(wire, cath, WIRE_035, CATH_6F, noise="low", seed=4)
    assert not truth.tip_visible
    det = segment_wire(img, carm.mm_per_px_at_isocentre)
    assert not det.found and "border" in det.reason


def test_tools_running_out_of_the_image_at_both_ends_are_at_the_border():
    """The catheter crosses the whole view, the wire's tip beyond it outside the image (a
    wire pushed down the ascending aorta): the tip has left the view, reported as at the
    border; a wire pulled back into a catheter that ends inside the image is not."""
    carm = load_carm()
    rend = FluoroRenderer(None, carm)
    wire, cath = _vertical_tool(carm, -80.0, cath_row=-40.0)
    img, truth = rend.render(wire, cath, WIRE_035, CATH_6F, noise="low", seed=4)
    assert not truth.tip_visible
    det = segment_wire(img, carm.mm_per_px_at_isocentre)
    assert not det.found and det.reason.startswith(AT_BORDER), det.reason
    wire, cath = _vertical_tool(carm, 420.0, cath_row=400.0)
    img, _truth = rend.render(wire, cath, WIRE_035, CATH_6F, noise="low", seed=4)
    det = segment_wire(img, carm.mm_per_px_at_isocentre)
    assert not det.found and det.reason.startswith(CATHETER_ONLY), det.reason


@pytest.mark.parametrize("gap_mm", [12.0, 30.0])
def test_a_tool_looping_out_of_the_image_and_back_still_shows_its_tip(gap_mm):
    """Wire buckled in the aorta (classic LCCA 42): the tools enter at the bottom, loop out
    of the image's bottom edge and back, crossing themselves, and the wire runs on to its
    tip inside the view. The longest skeleton path runs from border to border: not the
    tools leaving the view, the tip is on a branch of the skeleton."""
    from scipy.interpolate import splprep, splev

    carm = load_carm()
    rend = FluoroRenderer(None, carm)
    knots = np.array([(660, 1100), (660, 900), (640, 780), (560, 700), (450, 680), (340, 720),
                      (270, 820), (250, 950), (275, 1045), (330, 1050), (390, 980), (440, 850),
                      (455, 760), (458, 700), (460, 600)], float)
    tck, _u = splprep(knots.T, s=0)
    pts = np.array([_at_px(carm, q) for q in np.array(splev(np.linspace(0, 1, 400), tck)).T])
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
    cath = pts[:np.searchsorted(s, s[-1] - gap_mm)]
    img, truth = rend.render(scenes.resample(pts, 0.5), scenes.resample(cath, 0.5), WIRE_035,
                             CATH_6F, noise="low", seed=4)
    assert truth.tip_visible
    det = segment_wire(img, carm.mm_per_px_at_isocentre)
    assert det.found, det.reason
    assert _err_mm(det, truth, carm) < 0.5


@pytest.mark.parametrize("seed", [1, 2])
def test_faint_wire_shaft_between_the_catheter_and_the_opaque_tip_is_bridged(classic, seed):
    # 0.014" wire, high noise over the contrast roadmap: the non-opaque shaft beyond the
    # catheter tip fades into the noise; the opaque distal part must still be joined to the tool
    _, carm, rend = classic
    pose = scenes.tool_pose(scenes.phantom_wire_path("classic", "LCCA"), 259.5, gap_mm=23.4, roll_deg=123.0)
    img, truth = rend.render(pose.guidewire, pose.catheter, WIRE_014, CATH_5F, roadmap=True, noise="high", seed=seed)
    assert truth.tip_visible
    det = segment_wire(img, carm.mm_per_px_at_isocentre)
    assert det.found, det.reason
    assert _err_mm(det, truth, carm) < 0.5


@pytest.fixture(scope="module")
def vertebral():
    from navigator.anatomy.phantoms import build_phantom

    an = build_phantom("vertebral", 2000)
    carm = load_carm().centred_on(scenes.view_points(an))
    return an, carm, FluoroRenderer(an, carm)


@pytest.mark.parametrize("insertion,gap", [(298.0, 20.1), (305.0, 20.6)])
def test_wire_beside_its_own_catheter_loop_is_found_on_the_skeleton_branch(vertebral, insertion, gap):
    # vertebral arch -> RCCA: the catheter loops back on itself and the wire runs up beside
    # it, so the longest skeleton path follows the catheter loop and misses the wire
    _, carm, rend = vertebral
    pose = scenes.tool_pose(scenes.phantom_wire_path("vertebral", "RCCA"), insertion, gap_mm=gap, roll_deg=155.0)
    img, truth = rend.render(pose.guidewire, pose.catheter, WIRE_035, CATH_6F, noise="low", seed=0)
    assert truth.tip_visible
    det = segment_wire(img, carm.mm_per_px_at_isocentre)
    assert det.found, det.reason
    assert _err_mm(det, truth, carm) < 0.5


def test_fused_kernels_match_the_reference_filters():
    import cv2

    from navigator.imaging.segment import _bin2_sqrt, ridge_response

    rng = np.random.default_rng(3)
    img = rng.integers(0, 256, (64, 80)).astype(np.uint8)
    ref = cv2.sqrt(cv2.resize(img.astype(np.float32), (40, 32), interpolation=cv2.INTER_AREA))
    assert np.allclose(_bin2_sqrt(img), ref, atol=1e-5)
    g = cv2.GaussianBlur(ref, (0, 0), 1.0)
    h, w = g.shape
    best = np.full((h - 4, w - 4), -np.inf, np.float32)
    for dx, dy in ((2, 0), (2, 1), (2, 2), (1, 2), (0, 2), (-1, 2), (-2, 2), (-2, 1)):
        best = np.maximum(best, np.minimum(g[2 + dy:h - 2 + dy, 2 + dx:w - 2 + dx], g[2 - dy:h - 2 - dy, 2 - dx:w - 2 - dx]))
    want = np.zeros_like(g)
    want[2:-2, 2:-2] = np.maximum(best - g[2:-2, 2:-2], 0)
    assert np.allclose(ridge_response(g), want, atol=1e-6)


def _folded_wire(catheter, carm, straight_mm, r_mm, fold):
    """(N, 3) guidewire: `straight_mm` straight beyond the catheter's tip, then (fold) a half
    circle of radius r_mm across the beam and straight back to touch the wire 2 mm beyond
    the catheter's tip, the true tip there (a loop in the image); unfolded, the same length
    straight on."""
    t = catheter[-1] - catheter[-4]
    t /= np.linalg.norm(t)
    side = np.cross(t, carm.basis[2])
    side /= np.linalg.norm(side)
    leg = catheter[-1] + np.arange(0.5, straight_mm + 1e-9, 0.5)[:, None] * t
    if not fold:
        s = np.arange(straight_mm + 0.5, 2 * straight_mm + np.pi * r_mm, 0.5)
        return np.vstack([catheter, leg, catheter[-1] + s[:, None] * t])
    th = np.radians(np.arange(5.0, 180.0 + 1e-9, 5.0))
    arc = leg[-1] + r_mm * (np.sin(th)[:, None] * t + (1 - np.cos(th))[:, None] * side)
    end = catheter[-1] + 2.0 * t + 0.3 * side
    u = np.linspace(0.0, 1.0, int(np.linalg.norm(end - arc[-1]) / 0.5) + 2)[1:, None]
    return np.vstack([catheter, leg, arc, arc[-1] + u * (end - arc[-1])])


@pytest.mark.parametrize("radii,insertion,noise", [
    ((WIRE_014, CATH_5F), 260, "low"),
    ((WIRE_035, CATH_6F), 240, "medium"),
    ((WIRE_035, CATH_6F), 280, "high"),
])
def test_a_wire_folded_back_on_itself_is_not_taken_for_a_wire_ending_at_the_fold(classic, radii,
                                                                                  insertion, noise):
    # 12 mm of wire beyond the catheter folded back to it: the wire's path ends at the
    # fold's apex, 11-13 mm from the true tip (which the code before took for the tip); the
    # segmenter says the wire is folded instead
    from navigator.imaging.render import render_frame
    from navigator.imaging.segment import FOLDED

    an, carm, _ = classic
    pose = scenes.tool_pose(scenes.phantom_wire_path("classic", "LCCA"), insertion, gap_mm=0.0)
    gw = _folded_wire(pose.catheter, carm, 12.0, 2.5, fold=True)
    img, truth = render_frame(an, carm, gw, pose.catheter, *radii, noise=noise, seed=3)
    assert truth.tip_visible
    det = segment_wire(img, carm.mm_per_px_at_isocentre)
    assert not det.found and det.reason.startswith(FOLDED), det.reason
    # the same length of wire unfolded: its tip is found
    gw = _folded_wire(pose.catheter, carm, 12.0, 2.5, fold=False)
    img, truth = render_frame(an, carm, gw, pose.catheter, *radii, noise=noise, seed=3)
    det = segment_wire(img, carm.mm_per_px_at_isocentre)
    assert det.found, det.reason
    assert _err_mm(det, truth, carm) < 0.5


def test_only_a_small_loop_whose_rim_the_tip_lies_on_reads_as_a_fold():
    import cv2

    from navigator.imaging.segment import _loop_at

    def ring(r):
        sk = np.zeros((200, 200), np.uint8)
        cv2.circle(sk, (100, 100), r, 1, 1)
        sk[100 + r:, 100] = 1  # the tool's shaft leaving the loop
        return sk.astype(bool)

    small, large = ring(8), ring(60)
    assert 150 < _loop_at(small, np.array([100.0, 92.0]), 3.0, 1000.0) < 250  # on its rim
    assert _loop_at(small, np.array([100.0, 100.0]), 3.0, 1000.0) == 0  # inside, off the rim
    assert _loop_at(small, np.array([100.0, 60.0]), 3.0, 1000.0) == 0   # away from it
    assert _loop_at(large, np.array([100.0, 42.0]), 3.0, 1000.0) == 0   # too large a loop
    assert _loop_at(large, np.array([100.0, 45.0]), 3.0, 1e5) == 0      # a tip inside it
