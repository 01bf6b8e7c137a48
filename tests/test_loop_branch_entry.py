"""A tip that enters the route's next, narrower vessel ahead of the plan resumes from there."""

import numpy as np

from navigator import loop as L
from test_loop_state_machine import MM_PER_PX, project


def arch_and_branch():
    """Lumen centres (N,3) mm and radii (N,): an aorta along +z (radius 14 mm, nodes 0-7 at
    z = 0..70) that the route follows past a branch leaving along the beam (+y) at z = 40,
    then turns back into (nodes 8-11, radius 6 mm, y = 20..50): past the ostium and back."""
    aorta = [[0.0, 0.0, 10.0 * i] for i in range(8)]
    branch = [[0.0, 20.0 + 10.0 * i, 40.0] for i in range(4)]
    return np.array(aorta + branch), np.array([14.0] * 8 + [6.0] * 4)


def test_the_node_of_the_narrower_vessel_that_holds_the_tip_is_found():
    c, r = arch_and_branch()
    lim = L.LoopLimits()
    assert L.branch_entered_node([1.0, 31.0, 41.0], c, r, 4, lim) == 9   # 11 mm into it
    assert L.branch_entered_node([1.0, 31.0, 41.0], c, r, 8, lim) == -1  # not ahead of k+1
    assert L.branch_entered_node([0.0, 5.0, 40.0], c, r, 4, lim) == -1   # in node 4's lumen
    # in the branch's lumen but within 2 margins of the aorta's: at the ostium, where one
    # view's depth is ambiguous
    assert L.branch_entered_node([0.0, 17.0, 40.0], c, r, 4, lim) == -1
    assert L.branch_entered_node([0.0, 19.0, 40.0], c, r, 4, lim) == 8
    assert L.branch_entered_node([0.0, 0.0, 60.0], c, r, 2, lim) == -1   # the same aorta on
    assert L.branch_entered_node([9.0, 31.0, 41.0], c, r, 4, lim) == -1  # beside its lumen
    assert L.branch_entered_node(None, c, r, 4, lim) == -1
    assert L.branch_entered_node([1.0, 31.0, 41.0], c, 6.0, 4, lim) == -1  # one radius


def test_decide_skips_to_the_branch_node_the_tip_has_reached_though_the_image_lags():
    """The branch runs along the beam: in the image the tip lies on node 4, lagging node 5.
    From the image alone the loop would push on along the aorta past the ostium the tip has
    taken (on the twin that pulls the tip back out of it, classic RCCA 47)."""
    c, r = arch_and_branch()
    px = project(c)
    tip_mm = np.array([1.0, 31.0, 41.0])
    obs = L.Observation(1.0, True, project(tip_mm)[0], tip_mm, 1)
    st = L.LoopState()
    dec = L.decide(obs, px[5], c[5], c, 5, MM_PER_PX, L.LoopLimits(), st, 1.0, False, False,
                   px, r)
    assert dec.kind == "skip" and dec.node == 9
    far = L.LoopState()
    dec = L.decide(L.Observation(1.0, True, px[4], c[4], 1), px[5], c[5], c, 5,
                   MM_PER_PX, L.LoopLimits(), far, 1.0, False, False, px, r)
    assert dec.kind != "skip"
