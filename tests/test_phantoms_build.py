"""Built-in arch phantoms: closed surfaces of realistic adult anatomy, annotated, deterministic."""

import dataclasses

import numpy as np
import pytest
import trimesh

from navigator.anatomy import phantoms as P
from navigator.anatomy._implicit import (
    edge_counts_ok,
    mesh_tubes,
    n_components,
    winding_numbers,
)
from navigator.anatomy.model import Anatomy
from navigator.errors import InputError

KINDS = P.PHANTOMS
MODERATE = 20000  # faces: resolution for the measurements on the mesh


@pytest.fixture(scope="module", params=KINDS)
def kind(request):
    return request.param


def _dihedral_deg(a: Anatomy, faces: np.ndarray) -> np.ndarray:
    """Angles between each given wall face and its wall neighbours."""
    adj = a.face_adjacency[faces]
    n = a.face_normals
    cos = np.einsum("ij,ikj->ik", n[faces], n[adj])
    return np.degrees(np.arccos(np.clip(cos[a.wall_faces[adj]], -1, 1)))


def test_phantom_default_is_watertight_one_component_with_outward_normals(kind):
    a = P.build_phantom(kind)
    assert edge_counts_ok(a.faces)
    assert (a.face_adjacency >= 0).all()
    assert n_components(a.faces, len(a.vertices)) == 1
    assert a.signed_volume > 0
    assert (a.face_areas > 0).all()
    assert a.name == kind


@pytest.mark.parametrize("faces", [600, 1000, 3000, MODERATE])
def test_phantom_face_count_follows_request(kind, faces):
    a = P.build_phantom(kind, faces)
    assert 0.9 * faces <= a.n_faces <= 1.1 * faces
    assert edge_counts_ok(a.faces) and n_components(a.faces, len(a.vertices)) == 1


def test_phantom_build_is_deterministic_and_cached():
    fresh = P.build_phantom.__wrapped__("bovine", 1500)
    again = P.build_phantom.__wrapped__("bovine", 1500)
    assert fresh is not again
    assert np.array_equal(fresh.vertices, again.vertices)
    assert np.array_equal(fresh.faces, again.faces)
    assert np.array_equal(fresh.cap_faces, again.cap_faces)
    assert fresh.vertices.tobytes() == again.vertices.tobytes()
    assert P.build_phantom("bovine", 1500) is P.build_phantom("bovine", 1500)


def _cap_groups(a: Anatomy):
    """Cap faces grouped by plane: list of (centroid, normal, area)."""
    idx = np.nonzero(a.cap_faces)[0]
    groups = []
    for i in idx:
        n, c = a.face_normals[i], a.face_centers[i]
        for g in groups:
            if n @ g[1] > 0.99 and abs((c - g[0]) @ g[1]) < 0.3:
                g[2].append(i)
                break
        else:
            groups.append((c, n, [i]))
    out = []
    for _, n, members in groups:
        w = a.face_areas[members]
        out.append(((a.face_centers[members] * w[:, None]).sum(0) / w.sum(), n, w.sum()))
    return out


@pytest.mark.parametrize("faces", [1000, MODERATE])
def test_caps_are_flat_discs_exactly_at_every_vessel_end(kind, faces):
    a = P.build_phantom(kind, faces)
    cl = P.phantom_centerlines(kind)
    ends = [(p[-1], p[-1] - p[-2], r[-1]) for name, (p, r) in cl.items()
            if name != "BCA"]  # the BCA ends in its bifurcation, not a cap
    ends.append((cl["aorta"][0][0], cl["aorta"][0][0] - cl["aorta"][0][1], cl["aorta"][1][0]))
    groups = _cap_groups(a)
    assert len(groups) == len(ends)
    for centre, normal, r in ends:
        normal = normal / np.linalg.norm(normal)
        g = min(groups, key=lambda g: np.linalg.norm(g[0] - centre))
        assert np.linalg.norm(g[0] - centre) < 0.1 * r + 0.2
        assert g[1] @ normal > 0.99
        # an inscribed polygon: at 1000 faces the vertebral's cap may be a square (64 %)
        lo = 0.6 if faces < 5000 else 0.9
        assert lo * np.pi * r**2 <= g[2] <= 1.02 * np.pi * r**2


# diameters (mm) the issue asks for; RSA (not listed) is held to the LSA's range
DIAMETERS = {"ascending": (28, 32), "descending": (22, 26), "BCA": (11, 13), "RCCA": (6, 8),
             "LCCA": (6, 8), "LSA": (9, 11), "RSA": (8, 10), "vertebral": (3.5, 4.5)}


def _segments(kind):
    """name -> centerline points (mm) where the vessel's own diameter applies."""
    cl = P.phantom_centerlines(kind)
    p, _ = cl["aorta"]
    z_top = p[:, 2].max()
    asc = p[: int(np.argmax(p[:, 2]))]
    desc = p[int(np.argmax(p[:, 2])):]
    out = {"ascending": asc[(asc[:, 2] > asc[0, 2] + 10) & (asc[:, 2] < z_top - 40)],
           "descending": desc[(desc[:, 2] < z_top - 50) & (desc[:, 2] > desc[-1, 2] + 10)]}
    for name, (q, r) in cl.items():
        if name == "aorta":
            continue
        par, par_r = cl["BCA"] if name in ("RCCA", "RSA") else cl["aorta"]
        outside = np.array([np.min(np.linalg.norm(par - x, axis=1) - par_r) for x in q]) > 0
        s = np.r_[0, np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))]
        s0 = s[int(np.argmax(outside))] + 12.0  # past the funnel-shaped ostium
        s1 = (0.7 if name == "BCA" else 0.9) * s[-1]  # the BCA tapers at its end
        out[name] = q[(s >= s0) & (s <= s1)]
    return out


def test_vessel_diameters_on_the_mesh_are_adult_sizes(kind):
    a = P.build_phantom(kind, MODERATE)
    mesh = trimesh.Trimesh(a.vertices, a.faces[a.wall_faces], process=False)
    for name, pts in _segments(kind).items():
        assert len(pts) >= 5, name
        _, dist, _ = trimesh.proximity.closest_point(mesh, pts[::3])
        lo, hi = DIAMETERS[name]
        assert lo <= 2 * dist.min() and 2 * dist.max() <= hi, (name, 2 * dist.min(), 2 * dist.max())


def test_default_resolution_keeps_every_vessel_open_and_near_its_size(kind):
    # at ~1000 faces a thin vessel is a prism of a few sides: its inscribed radius is at
    # least half the nominal one (a triangle's), never larger than the nominal one
    a = P.build_phantom(kind)
    mesh = trimesh.Trimesh(a.vertices, a.faces[a.wall_faces], process=False)
    for name, pts in _segments(kind).items():
        _, dist, _ = trimesh.proximity.closest_point(mesh, pts[::4])
        lo, hi = DIAMETERS[name]
        assert 0.5 * lo <= 2 * dist.min() and 2 * dist.max() <= hi, (name, 2 * dist.min())
        if name in ("ascending", "descending", "BCA", "LSA"):
            assert 0.9 * lo <= 2 * dist.min(), name


# the paper's failure analysis: Type I 65-90 deg ... Type III 25-45 deg; Type II between
ARCH_ALPHA = {"classic": (65, 90), "bovine": (45, 65), "vertebral": (25, 45)}


def _independent_alpha(kind):
    """Takeoff angles measured from the exported centerlines by a line fit (deg)."""
    cl = P.phantom_centerlines(kind)
    out = {}
    for name, (q, r) in cl.items():
        if name == "aorta":
            continue
        parent_name = "BCA" if name in ("RCCA", "RSA") else "aorta"
        pp, pr = cl[parent_name]
        j = int(np.argmin(np.linalg.norm(pp - q[0], axis=1)))
        j = min(max(j, 1), len(pp) - 2)
        tan = (pp[j + 1] - pp[j - 1]) / np.linalg.norm(pp[j + 1] - pp[j - 1])
        d_par = np.array([np.min(np.linalg.norm(pp - x, axis=1) - pr) for x in q])
        i0 = int(np.argmax(d_par > 0))  # the wall crossing
        s = np.r_[0, np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))]
        seg = q[(s >= s[i0]) & (s <= s[i0] + 2 * r[i0])]
        u = np.linalg.svd(seg - seg.mean(0))[2][0]
        u = u if u @ (seg[-1] - seg[0]) > 0 else -u
        out[name] = np.degrees(np.arccos(np.clip(u @ tan, -1, 1)))
    return out


def test_takeoff_angles_are_in_the_papers_ranges(kind):
    table = P.branch_takeoff(kind)
    measured = _independent_alpha(kind)
    assert set(table) == set(measured)
    lo, hi = ARCH_ALPHA[kind]
    for name, (alpha, radius) in table.items():
        assert abs(alpha - measured[name]) < 2.0, (name, alpha, measured[name])
        assert 25 <= alpha <= 90, name
        if name not in ("RCCA", "RSA"):  # arch branches carry the arch type
            assert lo <= alpha <= hi, (name, alpha)
        assert DIAMETERS[name][0] <= 2 * radius <= DIAMETERS[name][1]


def test_variants_have_their_branch_topology():
    names = {k: set(P.phantom_centerlines(k)) for k in KINDS}
    base = {"aorta", "BCA", "RCCA", "RSA", "LCCA", "LSA"}
    assert names["classic"] == base and names["bovine"] == base
    assert names["vertebral"] == base | {"vertebral"}

    def origin_index(kind, name):
        cl = P.phantom_centerlines(kind)
        return int(np.argmin(np.linalg.norm(cl["aorta"][0] - cl[name][0][0], axis=1)))

    for k in KINDS:  # BCA, LCCA, (vertebral), LSA in this order along the arch
        order = ["BCA", "LCCA"] + (["vertebral"] if k == "vertebral" else []) + ["LSA"]
        idx = [origin_index(k, n) for n in order]
        assert idx == sorted(idx), (k, idx)
    cl = P.phantom_centerlines("bovine")  # one shared ostium
    assert np.allclose(cl["BCA"][0][0], cl["LCCA"][0][0])
    for k in ("classic", "vertebral"):
        cl = P.phantom_centerlines(k)
        assert np.linalg.norm(cl["BCA"][0][0] - cl["LCCA"][0][0]) > 10


def test_branches_stay_apart_beyond_their_origins(kind):
    cl = P.phantom_centerlines(kind)
    ao, aor = cl["aorta"]
    names = [n for n in cl if n != "aorta"]

    def beyond(name):
        q, r = cl[name]
        outside = np.array([np.min(np.linalg.norm(ao - x, axis=1) - aor) for x in q]) > r
        s = np.r_[0, np.cumsum(np.linalg.norm(np.diff(q, axis=0), axis=1))]
        return outside & (s > 3 * r[0])

    for i, a_ in enumerate(names):
        for b_ in names[i + 1:]:
            if {a_, b_} <= {"BCA", "RCCA", "RSA"}:
                continue
            (qa, ra), (qb, rb) = cl[a_], cl[b_]
            ma, mb = beyond(a_), beyond(b_)
            gap = (np.linalg.norm(qa[ma][:, None] - qb[mb][None], axis=2)
                   - ra[ma][:, None] - rb[mb][None])
            assert gap.min() > 3.0, (a_, b_, gap.min())


def test_ostia_are_smooth_without_a_crease(kind):
    a = P.build_phantom(kind, MODERATE)
    vs = {v.name: v for v in P._vessels_cached(kind)}
    for v in vs.values():
        if v.parent is None:
            continue
        i0 = P._ostium_index(v, vs[v.parent])
        near = np.linalg.norm(a.face_centers - v.points[i0], axis=1) < 2 * v.radii[i0] + v.blend_mm
        worst = _dihedral_deg(a, np.nonzero(near & a.wall_faces)[0]).max()
        assert worst < 55.0, (v.name, worst)


def test_sharp_union_control_is_caught_by_the_smoothness_measure():
    vs = {v.name: v for v in P._vessels_cached("classic")}
    tubes = [dataclasses.replace(t, blend_mm=0.0) for t in P._tubes(tuple(vs.values()))]
    v, f, caps, _ = mesh_tubes(tubes, MODERATE, h_max=0.9)
    a = Anatomy(v, f, {}, caps)
    worst = []
    for name in ("BCA", "LCCA"):
        i0 = P._ostium_index(vs[name], vs["aorta"])
        near = np.linalg.norm(a.face_centers - vs[name].points[i0], axis=1) < 2 * vs[name].radii[i0] + 4
        worst.append(_dihedral_deg(a, np.nonzero(near & a.wall_faces)[0]).max())
    assert max(worst) > 55.0


def test_landmarks_lie_in_the_lumen_where_documented(kind):
    a = P.build_phantom(kind, MODERATE)
    cl = P.phantom_centerlines(kind)
    assert set(a.landmarks) == {"ascending_aorta", "descending_aorta", "start"} | (set(cl) - {"aorta"})
    inner = np.vstack([v for k, v in a.landmarks.items() if k not in ("ascending_aorta", "descending_aorta")])
    assert np.allclose(winding_numbers(a.vertices, a.faces, inner), 1.0, atol=1e-6)
    ao, aor = cl["aorta"]
    assert np.allclose(a.landmarks["ascending_aorta"][0], ao[0])
    assert np.allclose(a.landmarks["descending_aorta"][0], ao[-1])
    # start: in the descending aorta about one diameter above its distal end
    st = a.landmarks["start"][0]
    assert 0.8 * 2 * aor[-1] < np.linalg.norm(st - ao[-1]) < 1.2 * 2 * aor[-1]
    assert st[2] > ao[-1, 2]
    for t in ("LCCA", "RCCA"):  # one point, one radius before the distal cap
        pts = a.landmarks[t]
        q, r = cl[t]
        assert pts.shape == (1, 3)
        assert abs(np.linalg.norm(pts[0] - q[-1]) - r[-1]) < 0.5
    for b in set(cl) - {"aorta", "LCCA", "RCCA"}:
        pts = a.landmarks[b]
        q, r = cl[b]
        assert len(pts) >= 3, b
        parent = cl["BCA"] if b in ("RCCA", "RSA") else (ao, aor)
        first = np.min(np.linalg.norm(parent[0] - pts[0], axis=1) - parent[1])
        assert first > r[0], b  # starts outside the parent, about a diameter past the ostium
        # all on the branch's centerline, in order from the ostium to the tip
        assert np.all([np.min(np.linalg.norm(q - p, axis=1)) < 0.6 for p in pts])
        assert np.linalg.norm(pts[-1] - q[-1]) < 2 * r[-1] + 0.5


def test_world_frame_is_lps_with_a_candy_cane_arch(kind):
    cl = P.phantom_centerlines(kind)
    ao, _ = cl["aorta"]
    root, end = ao[0], ao[-1]
    top = ao[np.argmax(ao[:, 2])]
    assert root[0] < end[0] and root[1] < end[1]  # root right-anterior of the descending
    assert top[2] > root[2] + 30  # the arch on top
    assert root[2] - end[2] > 120  # the descending aorta runs down well below the root
    i_top = int(np.argmax(ao[:, 2]))
    desc = ao[i_top:]
    assert top[2] - desc[-1, 2] >= 120 + 40  # >= 120 mm of descending aorta below the arch
    for name in ("RCCA", "LCCA") + (("vertebral",) if kind == "vertebral" else ()):
        q, _ = cl[name]
        assert q[-1, 2] > top[2] + 40, name  # neck vessels go up
    assert cl["RSA"][0][-1, 0] < cl["LSA"][0][-1, 0] - 60  # right arm right, left arm left
    assert cl["RCCA"][0][-1, 0] < cl["LCCA"][0][-1, 0]


def test_bad_requests_raise_clear_input_errors():
    with pytest.raises(InputError, match="unknown phantom"):
        P.build_phantom("giraffe")
    with pytest.raises(InputError, match="faces"):
        P.build_phantom("classic", 10)
    with pytest.raises(InputError, match="unknown phantom"):
        P.phantom_centerlines("giraffe")
    with pytest.raises(InputError, match="unknown phantom"):
        P.branch_takeoff("giraffe")


def test_vessel_at_counts_a_branch_from_its_ostium_on(kind):
    """A point on a branch's centerline beyond its ostium is in that branch, at the arc
    length from the ostium; the part of the branch's centerline still inside the parent's
    lumen reads as the parent (a tip beside an ostium is not yet in the branch)."""
    vs = {v.name: v for v in P._vessels_cached(kind)}
    for name in ("BCA", "LCCA", "LSA"):
        v = vs[name]
        i0 = P._ostium_index(v, vs[v.parent])
        got, depth = P.vessel_at(kind, v.points[i0 + 10])
        assert got == name
        assert depth == pytest.approx(P._arclength(v.points[i0:i0 + 11])[-1], abs=1e-6)
        assert i0 > 5 and P.vessel_at(kind, v.points[0])[0] == v.parent  # 11-20 mm inside
    assert P.vessel_at(kind, vs["aorta"].points[5]) == ("aorta", pytest.approx(
        P._arclength(vs["aorta"].points[:6])[-1]))
    with pytest.raises(InputError, match="unknown phantom"):
        P.vessel_at("nope", [0, 0, 0])
