"""Write a plan to a rerun 0.41 recording (.rrd): mesh, regions, tree, path by primitive."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

PRIMITIVE_COLOURS = {"glide": (40, 120, 255), "rebound": (255, 150, 0),
                     "launch": (190, 60, 220), "start": (255, 255, 255)}


def _submesh(anatomy, mask: np.ndarray):
    F = anatomy.faces[mask]
    used, inv = np.unique(F, return_inverse=True)
    return anatomy.vertices[used], inv.reshape(-1, 3)


def write_rrd(path: str | Path, anatomy, plan, goal_faces: np.ndarray,
              avoid_faces: np.ndarray) -> Path:
    """Record `plan` on `anatomy` to `path` (goal/avoid: face ids). Returns the path."""
    os.environ.setdefault("RERUN_ANALYTICS", "0")
    import rerun as rr

    path = Path(path)
    rec = rr.RecordingStream("navigator_plan")
    rec.save(str(path))
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)  # LPS: z superior
    rec.log("world/anatomy", rr.Mesh3D(vertex_positions=anatomy.vertices,
                                       triangle_indices=anatomy.faces,
                                       albedo_factor=(200, 200, 200, 90)), static=True)
    for name, faces, colour in (("goal", goal_faces, (0, 200, 80, 200)),
                                ("avoid", avoid_faces, (230, 40, 40, 160))):
        mask = np.zeros(anatomy.n_faces, bool)
        mask[np.asarray(faces, dtype=np.int64)] = True
        if mask.any():
            v, f = _submesh(anatomy, mask)
            rec.log(f"world/regions/{name}", rr.Mesh3D(vertex_positions=v, triangle_indices=f,
                                                      albedo_factor=colour), static=True)
    T = plan.tree
    if T is not None and T.n > 1:
        pts, par = T.points, T.parents
        child = np.nonzero(par >= 0)[0]
        segs = np.stack([pts[par[child]], pts[child]], axis=1)
        rec.log("world/tree", rr.LineStrips3D(segs, colors=(150, 150, 150), radii=0.08),
                static=True)
        rec.log("world/tree/nodes", rr.Points3D(pts, radii=0.15, colors=(120, 120, 120)),
                static=True)
    if plan.nodes:
        for prim, colour in PRIMITIVE_COLOURS.items():
            strips = []
            for a, b in zip(plan.nodes[:-1], plan.nodes[1:]):
                if b.primitive != prim:
                    continue
                s = [a.point] + ([b.tip] if b.tip is not None else []) + [b.point]
                strips.append(np.asarray(s))
            if strips:
                rec.log(f"world/path/{prim}", rr.LineStrips3D(strips, colors=colour, radii=0.4),
                        static=True)
        P = plan.points
        cols = [PRIMITIVE_COLOURS[n.primitive] for n in plan.nodes]
        rec.log("world/path/nodes", rr.Points3D(P, colors=cols, radii=0.6), static=True)
        rec.log("world/start", rr.Points3D(P[:1], colors=(255, 255, 0), radii=1.2), static=True)
    rec.flush()
    rec.disconnect()
    return path
