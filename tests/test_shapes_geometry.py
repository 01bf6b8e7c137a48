"""Hand-made test shapes: closed, outward, caps on the ends, radii and landmarks right."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from navigator.anatomy import shapes
from navigator.anatomy._implicit import edge_counts_ok, n_components, winding_numbers

SHAPES = {
    "straight_tube": lambda: shapes.straight_tube(60, 5, faces=2000),
    "straight_tube_oblique": lambda: shapes.straight_tube(40, 4, faces=800, axis=(1, 2, -1)),
    "bend": lambda: shapes.bend(30, 5, 90, 20, faces=3000),
    "bend_150": lambda: shapes.bend(20, 4, 150, 10, faces=2000),
    "t_junction": lambda: shapes.t_junction(5, 3, faces=4000),
    "t_junction_45": lambda: shapes.t_junction(6, 2.5, angle_deg=45, faces=3000),
    "torus": lambda: shapes.torus(30, 5, faces=2000),
}


@pytest.fixture(scope="module", params=sorted(SHAPES))
def shape(request):
    return request.param, SHAPES[request.param]()


def test_shape_is_watertight_one_component_with_outward_normals(shape):
    name, a = shape
    assert edge_counts_ok(a.faces), name
    assert (a.face_adjacency >= 0).all()
    assert n_components(a.faces, len(a.vertices)) == 1
    assert a.signed_volume > 0
    assert (a.face_areas > 0).all()


@pytest.mark.parametrize("faces", [500, 2000, 8000])
def test_shape_face_count_follows_request(faces):
    for make in (lambda: shapes.straight_tube(faces=faces), lambda: shapes.bend(faces=faces),
                 lambda: shapes.torus(faces=faces), lambda: shapes.t_junction(faces=faces)):
        n = make().n_faces
        assert 0.9 * faces <= n <= 1.1 * faces, (faces, n)


def _cap_planes(a):
    """Cap faces grouped by plane: list of (centre, normal, area)."""
    n = a.face_normals[a.cap_faces]
    c = a.face_centers[a.cap_faces]
    ar = a.face_areas[a.cap_faces]
    groups = []
    for i in range(len(n)):
        for g in groups:
            if n[i] @ g[1] > 0.99 and abs((c[i] - g[0]) @ g[1]) < 0.2:
                g[2].append(i)
                break
        else:
            groups.append((c[i], n[i], [i]))
    return [(c[g[2]].mean(0), g[1], ar[g[2]].sum()) for g in groups]


# cap discs are inscribed polygons of the tube's cross-section
@pytest.mark.parametrize("make,radii,rim_loss", [
    (lambda: shapes.straight_tube(60, 5, faces=2000), [5, 5], 0.05),
    (lambda: shapes.bend(30, 5, 90, 20, faces=3000), [5, 5], 0.05),
    (lambda: shapes.t_junction(5, 3, faces=4000), [5, 5, 3], 0.1),
    (lambda: shapes.t_junction(5, 3, faces=800), [5, 5, 3], 0.6),
])
def test_caps_are_flat_discs_at_the_tube_ends(make, radii, rim_loss):
    a = make()
    planes = _cap_planes(a)
    assert len(planes) == len(radii)
    areas = np.array(sorted(p[2] for p in planes))
    r = np.sort(np.array(radii, float))
    assert np.all(areas <= np.pi * r**2 * 1.02), (areas, r)
    assert np.all(areas >= np.pi * (r - rim_loss) ** 2), (areas, r)
    # no wall face lies flat in a cap, facing either way (a fold or an unmarked cap)
    for centre, normal, _ in planes:
        on = np.abs((a.face_centers - centre) @ normal) < 1e-6
        on &= np.linalg.norm(a.face_centers - centre, axis=1) < max(radii) * 1.05
        assert not (on & ~a.cap_faces & (np.abs(a.face_normals @ normal) > 0.999)).any()
        assert (a.face_normals[a.cap_faces] @ normal > 0.99).sum() > 0
    assert not a.cap_faces.all()


def test_torus_has_no_caps():
    assert not shapes.torus().cap_faces.any()


@pytest.mark.parametrize("name,radius,centerline", [
    ("straight", 5.0, lambda: np.c_[np.zeros(20), np.zeros(20), np.linspace(8, 52, 20)]),
    ("bend", 5.0, lambda: shapes.bend_centerline(30, 90, 20, np.linspace(8, 79, 30))[0]),
])
def test_tube_wall_is_one_radius_from_the_centerline(name, radius, centerline):
    a = shapes.straight_tube(60, 5, faces=4000) if name == "straight" else shapes.bend(faces=6000)
    wall = a.triangles[a.wall_faces].reshape(-1, 3)
    d, _ = cKDTree(wall).query(centerline())
    assert np.all(np.abs(d - radius) < 0.05 * radius), d


def test_t_junction_branch_has_its_radius_and_joins_smoothly():
    a = shapes.t_junction(5, 3, faces=12000)
    br = np.c_[np.linspace(12, 25, 10), np.zeros(10), np.full(10, 30.0)]
    main = np.c_[np.zeros(10), np.zeros(10), np.r_[np.linspace(6, 18, 5), np.linspace(42, 54, 5)]]
    wall = a.triangles[a.wall_faces].reshape(-1, 3)
    tree = cKDTree(wall)
    assert np.allclose(tree.query(br)[0], 3.0, atol=0.25)
    assert np.allclose(tree.query(main)[0], 5.0, atol=0.3)
    # smooth fillet: no crease between adjacent wall faces around the junction
    near = np.linalg.norm(a.face_centers - [5.0, 0, 30.0], axis=1) < 6.0
    adj = a.face_adjacency
    n = a.face_normals
    f = np.nonzero(near & a.wall_faces)[0]
    cos = np.einsum("ij,ikj->ik", n[f], n[adj[f]])
    wall_nb = a.wall_faces[adj[f]]
    assert np.degrees(np.arccos(np.clip(cos[wall_nb], -1, 1))).max() < 35.0


def test_shape_landmarks_lie_inside_the_lumen(shape):
    name, a = shape
    pts = np.vstack([v for k, v in a.landmarks.items() if k != "descending_aorta"])
    w = winding_numbers(a.vertices, a.faces, pts)
    assert np.allclose(w, 1.0, atol=1e-6), (name, w)
    if "descending_aorta" in a.landmarks:  # access point is the centre of a cap
        p = a.landmarks["descending_aorta"][0]
        caps = a.face_centers[a.cap_faces]
        assert np.linalg.norm(caps - p, axis=1).min() < 5.0


def test_t_junction_is_deterministic():
    a, b = shapes.t_junction(faces=2000), shapes.t_junction(faces=2000)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)


def test_shapes_reject_impossible_sizes():
    with pytest.raises(ValueError):
        shapes.bend(bend_radius_mm=4, tube_radius_mm=5)
    with pytest.raises(ValueError):
        shapes.torus(R=3, r=5)
    with pytest.raises(ValueError):
        shapes.straight_tube(length_mm=-1)
    with pytest.raises(ValueError):
        shapes.t_junction(branch_length_mm=5)
