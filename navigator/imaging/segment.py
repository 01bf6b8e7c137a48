"""Guidewire segmentation: frame -> ordered wire centerline (base to tip) and tip pixel.

Classical pipeline (budget: a few ms per 1024 x 1024 frame, one core):
1. downscale to a working size (~512 px; an 8-bit frame of twice that size: a fused numba
   2 x 2 mean), sqrt (variance-stabilises quantum noise), Gaussian smoothing;
2. a two-sided ridge filter (8 directions o, |o| ~ 2 px, one fused numba pass):
   max_o min(G(p + o), G(p - o)) - G(p): a dark line must be darker than BOTH sides, which
   rejects the edges of bones and of contrast-filled vessels; normalised by a robust noise
   estimate;
3. hysteresis threshold, connected components, the strongest long component is the tool
   (wire, possibly inside a catheter);
4. skeleton + longest geodesic path (numba BFS) -> ordered pixels; components near a path end
   are joined (within 20 px: any strong or >= 2 mm long one; up to 20 mm ahead, in a cone
   around the end's direction: a strong elongated one, the opaque wire tip beyond a faint
   shaft); when the longest path reads as catheter only, the paths to the skeleton's other
   branches are tried (a tool lying over itself), accepting a wire that ends at the branch
   end and lies clear of the longest path;
5. on the full-resolution image: lateral profiles along the path (background: a quadratic
   fitted to their outer parts, refitted once without much darker samples such as another
   strand of the tool, so a contrast-filled vessel's own profile cancels) give a
   sub-pixel centreline, the FWHM, and the relative darkness at 0.58 mm beside the path
   (inside any catheter >= 4 F, beyond a thin wire): a path end still dark there (t-test
   against the profile noise, and >= 18 % of the centre darkness, and not thinner than the
   other end) is the catheter; both ends catheter, or a catheter-wide path -> "not found";
   the wire runs from the last catheter-dark sample (moved distally past a partly wire-like
   stretch: the radio-opaque wire segment inside the catheter) to the other end, whose tip is refined
   to sub-pixel by the half-contrast crossing along the wire axis. Without a catheter the
   base is the end entering from the image border, else the end away from the prior tip.
   A tip within a profile's reach of the border is kept only when the wire visibly ends:
   the wire-to-background step along its axis, measured inside the image, is at least half
   the wire's lateral depth.
6. a wire folded back on itself: its path runs up one leg and ends at the fold's apex, the
   true tip lying back near the catheter. A small hole of the skeleton (2-300 mm^2) whose
   rim the detected tip lies on (both the hole and the outside within 1.5 mm of it; a tip
   inside a large loop of the tool sees only the hole) -> "not found" (FOLDED).
Pixels are (col, row) of the input image.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import lru_cache

import cv2
import numpy as np
from numba import njit

from navigator.errors import InputError


@dataclass(frozen=True)
class SegmentParams:
    """Tuning of `segment_wire` (pixels of the working image unless named _mm / _full)."""

    work_px: int = 512              # longer side of the working image
    smooth_sigma: float = 1.0       # Gaussian sigma before the ridge filter
    z_high: float = 6.0             # seed threshold (noise units)
    z_low: float = 3.0              # grow threshold
    min_length_mm: float = 4.0      # shortest tool component accepted
    min_wire_mm: float = 3.0        # shortest visible wire beyond the catheter
    catheter_probe_mm: float = 0.58 # lateral probe: beyond a 0.038" wire's radius, inside a 4 F catheter
    wire_max_fwhm_mm: float = 1.05  # a path this wide (FWHM) everywhere is a catheter (0.038" < 1 mm)
    catheter_min_ratio: float = 0.15  # ... and at least this fraction of the centre attenuation
    catheter_dark_ratio: float = 0.2  # ... or of the centre darkness
    wire_cath_fraction: float = 0.25  # the wire part may look catheter-like at most this often
    thin_end_ratio: float = 0.85    # an end this much thinner (FWHM) than the other is wire
    catheter_step_t: float = 6.0    # t statistic of the catheter's darkness beside the path
    link_weak_mm: float = 2.0       # a component this long joins a path end without a z_high seed
    link_far_mm: float = 20.0       # farthest gap bridged to a strong component ahead of a path end
    link_far_cone_deg: float = 50.0 # ... within this angle of the end's direction
    trim_fraction: float = 0.4      # path ends weaker than this fraction of their neighbourhood: cut
    catheter_max_mm: float = 2.4    # widest catheter expected (7 F): the background lies beyond
    profile_half_full: float = 14.0 # lateral profile half-length (full-res px)
    fold_min_area_mm2: float = 2.0  # a loop of the tool's skeleton enclosing this much ...
    fold_max_area_mm2: float = 300.0  # ... at most (a fold of a few cm of wire) ...
    fold_near_mm: float = 1.5       # ... whose rim the tip lies on: the wire is folded back
                                    # on itself and its apex, not its tip, ends the path


AT_BORDER = "tip at the image border"  # not found: the wire runs into the image's edge
CATHETER_ONLY = "only catheter visible"  # the reasons for a tool seen without its wire
FOLDED = "wire folded back on itself"  # not found: the path ends at a loop's apex
# not found: a catheter seen without its wire, both of the path's ends at the border
THROUGH = f"{AT_BORDER} (the tools run out of the image at both ends)"


@dataclass(frozen=True)
class WireDetection:
    """Result of `segment_wire`. Pixels (col, row) of the input image; nan when not found."""

    found: bool
    tip_px: np.ndarray                    # (2,)
    centerline_px: np.ndarray             # (N, 2) wire, base (catheter tip or path start) to tip
    tip_direction: np.ndarray             # (2,) unit, pointing distally
    catheter_tip_px: np.ndarray           # (2,) where the wire leaves the catheter (nan: none seen)
    tool_px: np.ndarray                   # (K, 2) the whole tool path (catheter + wire)
    width_px: float                       # wire FWHM (full-res px)
    score: float                          # mean ridge response of the tool (noise units)
    reason: str = ""                      # why not found
    timings_ms: dict = field(default_factory=dict)

    def to_dict(self, mm_per_px: float | None = None) -> dict:
        d = {"found": self.found, "reason": self.reason,
             "tip_px": None if not self.found else [round(float(v), 3) for v in self.tip_px],
             "centerline_px": [[round(float(a), 2), round(float(b), 2)] for a, b in self.centerline_px],
             "catheter_tip_px": (None if not np.isfinite(self.catheter_tip_px).all()
                                 else [round(float(v), 2) for v in self.catheter_tip_px]),
             "width_px": round(float(self.width_px), 3) if np.isfinite(self.width_px) else None,
             "score": round(float(self.score), 2)}
        if mm_per_px is not None and self.found:
            seg = np.linalg.norm(np.diff(self.centerline_px, axis=0), axis=1).sum()
            d["visible_wire_mm"] = round(float(seg * mm_per_px), 2)
            d["width_mm"] = round(float(self.width_px * mm_per_px), 3)
        return d


def _not_found(reason: str, timings: dict, score: float = 0.0, tool=None) -> WireDetection:
    nan2 = np.full(2, np.nan)
    return WireDetection(False, nan2, np.zeros((0, 2)), nan2, nan2,
                         np.zeros((0, 2)) if tool is None else tool, float("nan"), score, reason, timings)


def to_grey(image: np.ndarray) -> np.ndarray:
    """(H, W) float32 grey from 8/16-bit or float, grey or BGR/BGRA."""
    img = np.asarray(image)
    if img.ndim == 3:
        if img.shape[2] == 1:
            img = img[:, :, 0]
        elif img.shape[2] in (3, 4):
            code = cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
            img = cv2.cvtColor(img if img.dtype != np.float64 else img.astype(np.float32), code)
        else:
            raise InputError(f"image has {img.shape[2]} channels; expected 1, 3 or 4")
    if img.ndim != 2 or min(img.shape) < 16:
        raise InputError(f"image of shape {np.shape(image)} is not a 2D frame of at least 16 x 16 px")
    return img.astype(np.float32, copy=False)


# ---------------------------------------------------------------------------------------
@njit(cache=True)
def _bilinear(g, x, y):
    h, w = g.shape
    if x < 0.0:
        x = 0.0
    if y < 0.0:
        y = 0.0
    if x > w - 1.001:
        x = w - 1.001
    if y > h - 1.001:
        y = h - 1.001
    x0 = int(x)
    y0 = int(y)
    fx = x - x0
    fy = y - y0
    return ((1 - fx) * (1 - fy) * g[y0, x0] + fx * (1 - fy) * g[y0, x0 + 1]
            + (1 - fx) * fy * g[y0 + 1, x0] + fx * fy * g[y0 + 1, x0 + 1])


@njit(cache=True)
def _ridge_kernel(g, scale):
    """ridge_response(g) * scale, fused: the 8 directions o of about 2 px (0 .. 157.5 deg)
    (2,0) (2,1) (2,2) (1,2) (0,2) (-1,2) (-2,2) (-2,1) as (dx, dy)."""
    h, w = g.shape
    out = np.zeros((h, w), np.float32)
    for y in range(2, h - 2):
        a2 = g[y - 2]
        a1 = g[y - 1]
        c0 = g[y]
        b1 = g[y + 1]
        b2 = g[y + 2]
        o = out[y]
        for x in range(2, w - 2):
            m = min(c0[x + 2], c0[x - 2])
            m = max(m, min(b1[x + 2], a1[x - 2]))
            m = max(m, min(b2[x + 2], a2[x - 2]))
            m = max(m, min(b2[x + 1], a2[x - 1]))
            m = max(m, min(b2[x], a2[x]))
            m = max(m, min(b2[x - 1], a2[x + 1]))
            m = max(m, min(b2[x - 2], a2[x + 2]))
            m = max(m, min(b1[x - 2], a1[x + 2]))
            d = (m - c0[x]) * scale
            o[x] = d if d > 0 else np.float32(0.0)
    return out


def ridge_response(g: np.ndarray) -> np.ndarray:
    """(H, W) float32 two-sided dark-line response of a smoothed image:
    max over 8 directions o of min(g(p + o), g(p - o)) - g(p), clamped at 0 (0 at the border)."""
    return _ridge_kernel(np.ascontiguousarray(g, dtype=np.float32), np.float32(1.0))


@njit(cache=True)
def _bin2_sqrt(img):
    """(H // 2, W // 2) float32 sqrt of the 2 x 2 block means of an 8-bit image (= INTER_AREA
    halving, then sqrt)."""
    h, w = img.shape[0] // 2, img.shape[1] // 2
    out = np.empty((h, w), np.float32)
    for y in range(h):
        r0 = img[2 * y]
        r1 = img[2 * y + 1]
        for x in range(w):
            s = (np.float32(r0[2 * x]) + np.float32(r0[2 * x + 1]) + np.float32(r1[2 * x])
                 + np.float32(r1[2 * x + 1]))
            out[y, x] = np.sqrt(s * np.float32(0.25))
    return out


@njit(cache=True)
def _longest_path(mask):
    """Ordered (K, 2) int (row, col) of the longest geodesic path on an 8-connected
    skeleton mask (two BFS sweeps from an end)."""
    h, w = mask.shape
    ys = np.empty(h * w, np.int64)
    xs = np.empty(h * w, np.int64)
    n = 0
    for y in range(h):
        for x in range(w):
            if mask[y, x]:
                ys[n] = y
                xs[n] = x
                n += 1
    if n == 0:
        return np.zeros((0, 2), np.int64)
    idx = -np.ones((h, w), np.int64)
    for i in range(n):
        idx[ys[i], xs[i]] = i
    dist = np.empty(n, np.float64)
    prev = np.empty(n, np.int64)
    queue = np.empty(n, np.int64)
    start = 0
    far = 0
    for sweep in range(2):
        for i in range(n):
            dist[i] = -1.0
            prev[i] = -1
        # Dijkstra-lite: BFS in order of insertion with diagonal cost via two passes is
        # overkill; plain BFS on hops is enough for 1-px skeletons
        dist[start] = 0.0
        head = 0
        tail = 0
        queue[tail] = start
        tail += 1
        while head < tail:
            i = queue[head]
            head += 1
            y, x = ys[i], xs[i]
            for dy in range(-1, 2):
                for dx in range(-1, 2):
                    if dy == 0 and dx == 0:
                        continue
                    yy, xx = y + dy, x + dx
                    if yy < 0 or xx < 0 or yy >= h or xx >= w:
                        continue
                    j = idx[yy, xx]
                    if j < 0 or dist[j] >= 0.0:
                        continue
                    dist[j] = dist[i] + (1.4142135 if dx != 0 and dy != 0 else 1.0)
                    prev[j] = i
                    queue[tail] = j
                    tail += 1
        far = start
        for i in range(n):
            if dist[i] > dist[far]:
                far = i
        if sweep == 0:
            start = far
    k = 0
    j = far
    while j >= 0:
        k += 1
        j = prev[j]
    out = np.empty((k, 2), np.int64)
    j = far
    for m in range(k):
        out[k - 1 - m, 0] = ys[j]
        out[k - 1 - m, 1] = xs[j]
        j = prev[j]
    return out


@njit(cache=True)
def _bfs_prev(mask, sy, sx):
    """BFS tree on an 8-connected skeleton mask from pixel (sy, sx): (H, W) int64 flat index
    of each pixel's predecessor (-1 at the start, -2 where not reached)."""
    h, w = mask.shape
    prev = np.full((h, w), -2, np.int64)
    queue = np.empty(h * w, np.int64)
    prev[sy, sx] = -1
    queue[0] = sy * w + sx
    head, tail = 0, 1
    while head < tail:
        i = queue[head]
        head += 1
        y, x = i // w, i % w
        for dy in range(-1, 2):
            for dx in range(-1, 2):
                yy, xx = y + dy, x + dx
                if (dy == 0 and dx == 0) or yy < 0 or xx < 0 or yy >= h or xx >= w:
                    continue
                if mask[yy, xx] and prev[yy, xx] == -2:
                    prev[yy, xx] = i
                    queue[tail] = yy * w + xx
                    tail += 1
    return prev


def warm_up_branch_search() -> None:
    """Load the kernel only the skeleton branch search runs (`_best_branch`; a first call in
    a run, compiled or read from the cache, stalled a frame by 590 ms)."""
    _bfs_prev(np.ones((4, 4), np.bool_)[1:-1, 1:-1], 0, 0)  # the layout a skeleton crop has


def _branch_paths(skel: np.ndarray, path_rc: np.ndarray, min_branch: float) -> list:
    """Alternative tool paths on a skeleton whose longest path (path_rc, (K, 2) row, col) may
    have missed the wire: from either end of path_rc to every skeleton end point whose branch
    off path_rc is at least min_branch px long (a tool lying over itself). List of
    ((M, 2) row, col path, branch length px)."""
    sk = skel.astype(np.uint8)
    nb = cv2.filter2D(sk, -1, np.ones((3, 3), np.float32), borderType=cv2.BORDER_CONSTANT)
    ey, ex = np.nonzero((sk > 0) & (nb == 2))
    on_path = np.zeros(skel.shape, bool)
    on_path[path_rc[:, 0], path_rc[:, 1]] = True
    ends = [(y, x) for y, x in zip(ey, ex) if not on_path[y, x]]
    if not ends:
        return []
    w = skel.shape[1]
    out = []
    for sy, sx in (path_rc[0], path_rc[-1]):
        prev = _bfs_prev(skel, int(sy), int(sx))
        for y, x in ends:
            if prev[y, x] == -2:
                continue
            pts, i = [], y * w + x
            while i >= 0:
                pts.append((i // w, i % w))
                i = prev[i // w, i % w]
            pts = np.array(pts[::-1], np.int64)
            nb_len = int((~on_path[pts[:, 0], pts[:, 1]]).sum())
            if nb_len >= min_branch:
                out.append((pts, nb_len))
    return out


@njit(cache=True, fastmath=True)
def _lateral_profiles(img, pts, nrm, half, step, along):
    """(K, S) samples of img across the path: pts (K,2) x,y, unit normals (K,2); each sample
    the mean of 5 bilinear samples over +-along px along the tangent."""
    k = pts.shape[0]
    s = int(2 * half / step) + 1
    h, w = img.shape
    xmax = w - 1.001
    ymax = h - 1.001
    out = np.empty((k, s), np.float64)
    for i in range(k):
        nx, ny = nrm[i, 0], nrm[i, 1]
        tx, ty = -ny, nx
        for j in range(s):
            o = -half + j * step
            bx = pts[i, 0] + o * nx
            by = pts[i, 1] + o * ny
            acc = 0.0
            for q in range(5):
                a = (q - 2) * 0.5 * along
                x = min(max(bx + a * tx, 0.0), xmax)
                y = min(max(by + a * ty, 0.0), ymax)
                x0 = int(x)
                y0 = int(y)
                fx = x - x0
                fy = y - y0
                g00 = np.float64(img[y0, x0])
                g01 = np.float64(img[y0, x0 + 1])
                g10 = np.float64(img[y0 + 1, x0])
                g11 = np.float64(img[y0 + 1, x0 + 1])
                top = g00 + fx * (g01 - g00)
                acc += top + fy * (g10 + fx * (g11 - g10) - top)
            out[i, j] = acc * 0.2
    return out


@njit(cache=True)
def _axial_profile(img, p, t, n, s0, s1, step, lat):
    """Samples along p + s t (s in [s0, s1]), each the mean over lateral offsets +-lat."""
    m = int((s1 - s0) / step) + 1
    out = np.empty(m, np.float64)
    for i in range(m):
        s = s0 + i * step
        acc = 0.0
        cnt = 0
        o = -lat
        while o <= lat + 1e-9:
            acc += _bilinear(img, p[0] + s * t[0] + o * n[0], p[1] + s * t[1] + o * n[1])
            cnt += 1
            o += 0.5
        out[i] = acc / cnt
    return out


# ---------------------------------------------------------------------------------------
def _noise_scale(g: np.ndarray) -> float:
    """Robust std of pixel noise of the smoothed working image (from 2nd differences)."""
    return float(1.4826 * _abs_lap_median(np.ascontiguousarray(g, dtype=np.float32))) + 1e-6


@njit(cache=True)
def _abs_lap_median(g):
    """Median |horizontal 2nd difference| on every 3rd pixel of every 3rd row (4 px margin)."""
    sub = g[4:-4:3, 4:-4:3]
    h, w = sub.shape
    buf = np.empty(max(0, h - 2) * max(0, w - 2), np.float32)
    n = 0
    for y in range(1, h - 1):
        for x in range(1, w - 1):
            buf[n] = abs(sub[y, x + 1] + sub[y, x - 1] - np.float32(2.0) * sub[y, x])
            n += 1
    return np.median(buf[:n]) if n else 0.0


def _unit_normals(path: np.ndarray, span: int) -> np.ndarray:
    """(K, 2) unit normals of an ordered (K, 2) x,y path from central differences over span."""
    k = len(path)
    i0 = np.clip(np.arange(k) - span, 0, k - 1)
    i1 = np.clip(np.arange(k) + span, 0, k - 1)
    t = path[i1] - path[i0]
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
    return np.stack([-t[:, 1], t[:, 0]], axis=1)


def _profile_background(prof: np.ndarray, step: float, inner: float) -> np.ndarray:
    """(K, S) background under each lateral profile: a per-profile quadratic in the offset
    fitted to the samples with |offset| >= inner (so a contrast-filled vessel's own curved
    profile, or a brightness gradient, is not mistaken for the tool); refitted once without
    the outer samples much darker than the fit (another tool strand, or the same tool lying
    over itself, beside the path)."""
    s = prof.shape[1]
    off = (np.arange(s) - s // 2) * step
    out = np.nonzero(np.abs(off) >= inner)[0]
    A = np.stack([np.ones(len(out)), off[out], off[out] ** 2], axis=1)
    return _quadratic_background(np.ascontiguousarray(prof, dtype=np.float64), out, A,
                                 np.ascontiguousarray(np.linalg.pinv(A)), off)


@njit(cache=True)
def _quadratic_background(prof, out, A, pinv, off):
    k, s = prof.shape
    n = len(out)
    bg = np.empty((k, s), np.float64)
    y = np.empty(n, np.float64)
    r = np.empty(n, np.float64)
    for i in range(k):
        for j in range(n):
            y[j] = prof[i, out[j]]
        c0 = c1 = c2 = 0.0
        for j in range(n):
            c0 += pinv[0, j] * y[j]
            c1 += pinv[1, j] * y[j]
            c2 += pinv[2, j] * y[j]
        for j in range(n):
            r[j] = abs(y[j] - (c0 + c1 * A[j, 1] + c2 * A[j, 2]))
        mad = 1.4826 * np.median(r) + 1e-9
        m = np.zeros((3, 3))
        v = np.zeros(3)
        cnt = 0
        refit = False
        for j in range(n):
            if y[j] - (c0 + c1 * A[j, 1] + c2 * A[j, 2]) <= -3.0 * mad:
                refit = True
                continue
            cnt += 1
            for a in range(3):
                v[a] += A[j, a] * y[j]
                for b in range(3):
                    m[a, b] += A[j, a] * A[j, b]
        if refit and cnt >= 8:
            for a in range(3):
                m[a, a] += 1e-9
            c = np.linalg.solve(m, v)
            c0, c1, c2 = c[0], c[1], c[2]
        for j in range(s):
            bg[i, j] = c0 + c1 * off[j] + c2 * off[j] * off[j]
    return bg


def _profile_stats(prof: np.ndarray, step: float, bg: np.ndarray):
    """Per profile: (offset of the dark centroid px, FWHM px, depth) against background bg:
    depth, the darkest point within +-2.5 px; FWHM, the contiguous run at >= half depth
    through the centre only (noise dips elsewhere do not count); the centroid of that run."""
    return _profile_stats_kernel(np.ascontiguousarray(prof, dtype=np.float64),
                                 np.ascontiguousarray(bg, dtype=np.float64), float(step))


@njit(cache=True)
def _profile_stats_kernel(prof, bg, step):
    k, s = prof.shape
    mid = s // 2
    c = int(2.5 / step)
    cen = np.zeros(k)
    width = np.zeros(k)
    depth = np.empty(k)
    for i in range(k):
        dmax = -np.inf
        for j in range(mid - c, mid + c + 1):
            dmax = max(dmax, bg[i, j] - prof[i, j])
        depth[i] = dmax
        thr = 0.5 * max(dmax, 1e-9)
        left = 0
        while mid - left >= 0 and bg[i, mid - left] - prof[i, mid - left] >= thr:
            left += 1
        right = 0
        while mid + right < s and bg[i, mid + right] - prof[i, mid + right] >= thr:
            right += 1
        width[i] = max(left + right - 1, 0) * step
        sw = 0.0
        so = 0.0
        for j in range(mid - left + 1, mid + right):
            wgt = max(bg[i, j] - prof[i, j], 0.0)
            sw += wgt
            so += wgt * (j - mid) * step
        cen[i] = so / max(sw, 1e-9)
    return cen, width, depth


def _border_px(q, w: int, h: int) -> float:
    """px from the point q (col, row) to the nearest edge of a w x h image."""
    return min(q[0], q[1], w - 1 - q[0], h - 1 - q[1])


def _base_is_last(path: np.ndarray, w: int, h: int, prior_tip_px, near_px: float) -> bool:
    """Without a catheter: the base is the end entering from the image border; else the end
    farther from the prior tip (when the prior is near one end); else the end nearer a border."""
    b0, b1 = _border_px(path[0], w, h), _border_px(path[-1], w, h)
    if min(b0, b1) < 48.0 and max(b0, b1) > 3.0 * min(b0, b1) + 24.0:
        return b1 < b0
    if prior_tip_px is not None and np.isfinite(prior_tip_px).all():
        pr = np.asarray(prior_tip_px, dtype=np.float64)
        d0, d1 = np.linalg.norm(path[0] - pr), np.linalg.norm(path[-1] - pr)
        if min(d0, d1) < near_px:
            return d0 < d1
    return b1 < b0


def _median_filter_1d(v: np.ndarray, k: int) -> np.ndarray:
    """Running median of v over k samples (k made odd and <= len(v)), edges replicated."""
    if len(v) < 3:
        return v
    k = min(k | 1, (len(v) // 2) * 2 - 1 if len(v) % 2 == 0 else len(v))
    return _running_median(np.ascontiguousarray(v, dtype=np.float64), k)


@njit(cache=True)
def _running_median(v, k):
    n = len(v)
    r = k // 2
    out = np.empty(n, np.float64)
    win = np.empty(k, np.float64)
    for i in range(n):
        for j in range(k):
            win[j] = v[min(max(i - r + j, 0), n - 1)]
        for a in range(1, k):              # insertion sort (k is small)
            x = win[a]
            b = a - 1
            while b >= 0 and win[b] > x:
                win[b + 1] = win[b]
                b -= 1
            win[b + 1] = x
        out[i] = win[r]
    return out


def segment_wire(image: np.ndarray, mm_per_px: float | None = None, *, prior_tip_px=None,
                 params: SegmentParams = SegmentParams()) -> WireDetection:
    """Find the guidewire in one frame (dark tools on a brighter background).

    image: (H, W) or (H, W, 3|4), 8/16-bit or float. mm_per_px: pixel size at the anatomy
    (mm); default: the default rig's isocentre pixel scaled to this image width.
    prior_tip_px: (2,) expected tip (e.g. the tracker's prediction) to choose the tip end
    when the image alone cannot. Returns WireDetection (found False with a reason).
    """
    t0 = time.perf_counter()
    img = np.asarray(image)
    # an 8-bit grey frame is sampled as it is (the numba kernels read uint8); else float32
    grey = img if img.dtype == np.uint8 and img.ndim == 2 and min(img.shape) >= 16 else to_grey(image)
    h, w = grey.shape
    if mm_per_px is None:
        mm_per_px = default_mm_per_px(w)
    p = params
    scale = min(1.0, p.work_px / max(h, w))
    sw, sh = max(16, round(w * scale)), max(16, round(h * scale))
    if grey.dtype == np.uint8 and 2 * sw == w and 2 * sh == h:
        g = _bin2_sqrt(np.ascontiguousarray(grey))          # exact halving (the usual 1024 px frame)
    else:
        small = grey.astype(np.float32, copy=False)
        if scale < 1.0:
            small = cv2.resize(small, (sw, sh), interpolation=cv2.INTER_AREA)
        g = cv2.sqrt(np.maximum(small, 0))
    sx, sy = g.shape[1] / w, g.shape[0] / h
    work_mmpp = mm_per_px / sx
    g = cv2.GaussianBlur(g, (0, 0), p.smooth_sigma)
    sigma = _noise_scale(g)
    z = _ridge_kernel(g, np.float32(1.0 / sigma))
    t1 = time.perf_counter()
    low = (z > p.z_low).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStatsWithAlgorithm(low, 8, cv2.CV_32S, cv2.CCL_GRANA)
    if n <= 1:
        return _not_found("no line-like structure", {"ridge": (t1 - t0) * 1e3})
    # score components: need a seed above z_high and enough extent
    big = np.nonzero((np.maximum(stats[1:, cv2.CC_STAT_WIDTH], stats[1:, cv2.CC_STAT_HEIGHT]) * work_mmpp
                      >= 0.5 * p.min_length_mm) & (stats[1:, cv2.CC_STAT_AREA] >= 4))[0] + 1
    best, best_score = -1, 0.0
    for c in big:
        x0, y0, ww, hh = stats[c, :4]
        sl = (slice(y0, y0 + hh), slice(x0, x0 + ww))
        m = lab[sl] == c
        zc = z[sl][m]
        if zc.max() < p.z_high:
            continue
        sc = float(zc.sum())
        if sc > best_score:
            best, best_score = c, sc
    t2 = time.perf_counter()
    if best < 0:
        return _not_found("no tool above the noise", {"ridge": (t1 - t0) * 1e3, "label": (t2 - t1) * 1e3})
    from skimage.morphology import skeletonize

    bx, by, bw, bh = stats[best, :4]
    box = [bx, by, bx + bw, by + bh]
    comp_full = np.zeros(lab.shape, np.uint8)
    comp_full[by:by + bh, bx:bx + bw] = lab[by:by + bh, bx:bx + bw] == best
    merged = {int(best)}
    for _ in range(4):       # skeleton path; join strong components near its two ends; repeat
        x0, y0 = box[0], box[1]
        sl = (slice(box[1], box[3]), slice(box[0], box[2]))
        comp = comp_full[sl].astype(bool)
        skel = skeletonize(np.pad(comp, 1))[1:-1, 1:-1]
        path_rc = _longest_path(skel)
        if len(path_rc) < 2:
            break
        ends = [(int(path_rc[0, 1] + x0), int(path_rc[0, 0] + y0)),
                (int(path_rc[-1, 1] + x0), int(path_rc[-1, 0] + y0))]
        if _link_near(comp_full, box, lab, stats, z, ends, merged, p, work_mmpp):
            continue
        path_g = path_rc + np.array([y0, x0])
        if not _link_far(comp_full, box, lab, stats, z, path_g, merged, p, work_mmpp):
            break
    mean_z = float(z[sl][comp].mean())
    t3 = time.perf_counter()
    timings = {"ridge": (t1 - t0) * 1e3, "label": (t2 - t1) * 1e3, "path": (t3 - t2) * 1e3}
    if len(path_rc) < 3:
        return _not_found("tool too short", timings, mean_z)
    path_w = np.stack([path_rc[:, 1] + x0, path_rc[:, 0] + y0], axis=1).astype(np.float64)
    path_w = _trim_weak_ends(path_w, z, p.trim_fraction)
    length_mm = float(np.linalg.norm(np.diff(path_w, axis=0), axis=1).sum()) * work_mmpp
    full = np.stack([(path_w[:, 0] + 0.5) / sx - 0.5, (path_w[:, 1] + 0.5) / sy - 0.5], axis=1)
    if length_mm < p.min_length_mm:
        return _not_found(f"tool only {length_mm:.1f} mm long", timings, mean_z, full)
    det = _split_and_refine(grey, full, mm_per_px, prior_tip_px, p, mean_z, timings)
    if not det.found and (det.reason.startswith(CATHETER_ONLY) or det.reason == THROUGH):
        # the longest skeleton path may have missed the wire where the tool lies over itself
        # (a loop of it can reach the border: that path then runs out of the image twice)
        det = _best_branch(det, grey, skel, path_rc, (x0, y0), (sx, sy), mm_per_px, work_mmpp,
                           prior_tip_px, p, mean_z, timings)
    if det.found:
        area = _loop_at(skel, _to_box(det.tip_px, (sx, sy), (x0, y0)), p.fold_near_mm / work_mmpp,
                        p.fold_max_area_mm2 / work_mmpp ** 2)
        if area * work_mmpp ** 2 >= p.fold_min_area_mm2:
            det = _not_found(f"{FOLDED} (a loop of {area * work_mmpp ** 2:.0f} mm^2 at the "
                             "detected tip: its apex, not the tip)", timings, mean_z, det.tool_px)
    timings["refine"] = (time.perf_counter() - t3) * 1e3
    timings["total"] = (time.perf_counter() - t0) * 1e3
    return det


def _to_box(px: np.ndarray, scale, off) -> np.ndarray:
    """Full-resolution pixels (..., 2) (x, y) -> the working image's, less the box offset
    `off` (x0, y0); `scale` (sx, sy) working px per full px."""
    return (np.asarray(px, float) + 0.5) * np.asarray(scale, float) - 0.5 - np.asarray(off, float)


def _loop_at(skel: np.ndarray, xy: np.ndarray, near: float, max_area: float) -> int:
    """Area (px) of the largest hole of the skeleton `skel` (H, W) bool, at most max_area px
    (a small cycle: the wire folded back on itself), that the point xy (2,) (x, y) lies on
    the rim of: within `near` px of it lie both that hole and the outside (a tip inside a
    large loop of the tool sees only the hole); 0 when there is none. Only a window of
    2 sqrt(max_area) px either side of xy is labelled: a hole reaching beyond it counts as
    outside."""
    x, y = int(round(xy[0])), int(round(xy[1]))
    half = int(np.ceil(2.0 * np.sqrt(max_area)))  # room for a long, narrow fold
    y0, x0 = max(0, y - half), max(0, x - half)
    bg = np.pad(~skel[y0: y + half + 1, x0: x + half + 1], 1, constant_values=True)
    _n, lab, stats, _ = cv2.connectedComponentsWithStats(bg.astype(np.uint8), connectivity=4,
                                                         ltype=cv2.CV_32S)
    x, y = x - x0 + 1, y - y0 + 1
    r = int(np.ceil(near)) + 1
    wy, wx = max(0, y - r), max(0, x - r)
    win = lab[wy: y + r + 1, wx: x + r + 1]
    yy, xx = np.ogrid[wy: wy + win.shape[0], wx: wx + win.shape[1]]
    seen = np.unique(win[((xx - x) ** 2 + (yy - y) ** 2 <= near ** 2) & (win > 0)])
    outside = lab[0, 0]
    if outside not in seen:
        return 0
    holes = [int(stats[c, cv2.CC_STAT_AREA]) for c in seen if c != outside]
    return max([a for a in holes if a <= max_area], default=0)


def _best_branch(det, grey, skel, path_rc, off, scale, mm_per_px, work_mmpp, prior, p, score, timings):
    """`det`, or the detection along another skeleton path (to a branch end) that finds a wire
    ending at that branch end, at least 2 min_wire_mm long, and lying mostly on the branch
    (nearest the prior tip when there is one)."""
    has_prior = prior is not None and np.isfinite(prior).all()
    best, best_d = det, np.inf
    alts = _branch_paths(skel, path_rc, 2.0 * p.min_wire_mm / work_mmpp)[:6]
    if not alts:
        return det
    off_main = np.ones(skel.shape, np.uint8)
    off_main[path_rc[:, 0], path_rc[:, 1]] = 0
    dmain = cv2.distanceTransform(off_main, cv2.DIST_L2, 3)      # working px to the longest path
    for alt, nb_len in alts:
        pw = np.stack([alt[:, 1] + off[0], alt[:, 0] + off[1]], axis=1).astype(np.float64)
        full = np.stack([(pw[:, 0] + 0.5) / scale[0] - 0.5, (pw[:, 1] + 0.5) / scale[1] - 0.5], axis=1)
        d = _split_and_refine(grey, full, mm_per_px, prior, p, score, timings)
        if not d.found or np.linalg.norm(d.tip_px - full[-1]) * mm_per_px > p.min_wire_mm:
            continue
        wire_px = float(np.linalg.norm(np.diff(d.centerline_px, axis=0), axis=1).sum())
        if wire_px * mm_per_px < 2.0 * p.min_wire_mm or wire_px > 1.5 * nb_len / scale[0]:
            continue
        # the wire lies mostly clear of the longest path, farther than a catheter's width
        # (where the tool lies over itself, a catheter stretch can read as wire)
        box = _to_box(d.centerline_px, scale, off).astype(int)
        cx = np.clip(box[:, 0], 0, skel.shape[1] - 1)
        cy = np.clip(box[:, 1], 0, skel.shape[0] - 1)
        if float(np.mean(dmain[cy, cx] > p.catheter_max_mm / work_mmpp)) < 0.5:
            continue
        dist = float(np.linalg.norm(d.tip_px - prior)) if has_prior else 0.0
        if dist < best_d:
            best, best_d = d, dist
    return best


def _trim_weak_ends(path: np.ndarray, z: np.ndarray, frac: float, window: int = 25) -> np.ndarray:
    """Drop path ends whose ridge response (3 x 3 maximum of z) is below `frac` of the strongest running median
    over the `window` points next to that end (spurs into noise or vessel edges)."""
    if len(path) < 8:
        return path
    h, w = z.shape
    xi, yi = path[:, 0].astype(int), path[:, 1].astype(int)
    zp = np.zeros(len(path), np.float32)
    for dy in (-1, 0, 1):                      # 3 x 3 maximum of z at each path pixel
        for dx in (-1, 0, 1):
            zp = np.maximum(zp, z[np.clip(yi + dy, 0, h - 1), np.clip(xi + dx, 0, w - 1)])
    med = _median_filter_1d(zp, 5)
    lo, hi = 0, len(path)
    ref_hi = med[max(0, hi - window):hi].max()
    while hi - lo > 4 and med[hi - 1] < frac * ref_hi:
        hi -= 1
    ref_lo = med[lo:lo + window].max()
    while hi - lo > 4 and med[lo] < frac * ref_lo:
        lo += 1
    return path[lo:hi]


def _candidates(lab, stats, z, merged, e, radius: int):
    """The components not yet merged (6 px or more) with a pixel in the box of `radius` px
    around e (x, y): yields (label, (cx, cy, cw, ch), z values, window pixels (N, 2) x, y)."""
    h, w = lab.shape
    x0, x1 = max(0, int(e[0]) - radius), min(w, int(e[0]) + radius + 1)
    y0, y1 = max(0, int(e[1]) - radius), min(h, int(e[1]) + radius + 1)
    win = lab[y0:y1, x0:x1]
    for cnd in np.unique(win):
        cnd = int(cnd)
        if cnd == 0 or cnd in merged or stats[cnd, cv2.CC_STAT_AREA] < 6:
            continue
        cx, cy, cw, ch = (int(v) for v in stats[cnd, :4])
        zc = z[cy:cy + ch, cx:cx + cw][lab[cy:cy + ch, cx:cx + cw] == cnd]

        def pixels(c=cnd):
            wy, wx = np.nonzero(win == c)
            return np.stack([wx + x0, wy + y0], axis=1)

        yield cnd, (cx, cy, cw, ch), zc, pixels


def _merge(mask, box, lab, stats, merged, c: int, e, q) -> None:
    """Join component c into `mask` (in place) bridged by a line from end e to its pixel q
    (both (x, y) int); grow `box`."""
    cx, cy, cw, ch = stats[c, :4]
    mask[cy:cy + ch, cx:cx + cw] |= (lab[cy:cy + ch, cx:cx + cw] == c).astype(np.uint8)
    cv2.line(mask, e, q, 1, 1)
    box[:] = [min(box[0], cx, e[0]), min(box[1], cy, e[1]), max(box[2], cx + cw, e[0] + 1),
              max(box[3], cy + ch, e[1] + 1)]
    merged.add(c)


def _link_near(mask, box, lab, stats, z, ends, merged, p: SegmentParams, work_mmpp: float,
               radius: int = 20) -> bool:
    """Join into `mask` (in place, `box` grown) the strongest component with a pixel within
    `radius` px of each end point (bridged by a straight line): a wire broken by a low-contrast
    gap (e.g. where it leaves the catheter) stays one path. True when something was joined."""
    grew = False
    link_min_px = p.link_weak_mm / work_mmpp
    for e in ends:
        best_c, best_s, best_q = -1, 0.0, None
        for cnd, (_cx, _cy, cw, ch), zc, pixels in _candidates(lab, stats, z, merged, e, radius):
            # a seed above z_high, or a long weak line (a faint wire beyond the catheter: noise
            # above z_low is rare and short)
            if zc.max() < p.z_high and max(cw, ch) < link_min_px:
                continue
            if zc.sum() > best_s:
                pts = pixels()
                k = np.argmin(((pts - np.asarray(e)) ** 2).sum(axis=1))
                best_c, best_s, best_q = cnd, float(zc.sum()), (int(pts[k, 0]), int(pts[k, 1]))
        if best_c > 0:
            _merge(mask, box, lab, stats, merged, best_c, (int(e[0]), int(e[1])), best_q)
            grew = True
    return grew


def _link_far(mask, box, lab, stats, z, path_rc, merged, p: SegmentParams, work_mmpp: float) -> bool:
    """Join into `mask` (in place, `box` grown) a strong (a z_high seed, or twice min_wire_mm
    long), elongated component up to
    `link_far_mm` beyond a path end, its nearest pixel inside a cone around the end's
    direction and the component not running back towards the end (the wire's radio-opaque
    tip beyond a faint shaft leaving the catheter). path_rc: (K, 2) int (row, col) of the
    current path."""
    radius = int(p.link_far_mm / work_mmpp)
    min_ext = p.min_wire_mm / work_mmpp
    cos_cone = np.cos(np.radians(p.link_far_cone_deg))
    k = min(8, len(path_rc) - 1)
    grew = False
    for e_rc, b_rc in ((path_rc[0], path_rc[k]), (path_rc[-1], path_rc[-1 - k])):
        e = np.array([e_rc[1], e_rc[0]], np.float64)
        d = e - np.array([b_rc[1], b_rc[0]], np.float64)
        d /= max(np.linalg.norm(d), 1e-9)
        best_c, best_s, best_q = -1, 0.0, None
        for cnd, (_cx, _cy, cw, ch), zc, pixels in _candidates(lab, stats, z, merged, e, radius):
            if max(cw, ch) < min_ext:
                continue
            if (zc.max() < p.z_high and max(cw, ch) < 2.0 * min_ext) or zc.sum() <= best_s:
                continue
            pts = pixels().astype(np.float64)
            dist = np.linalg.norm(pts - e, axis=1)
            j = int(np.argmin(dist))
            if dist[j] > radius or dist[j] < 1.0:
                continue
            v = (pts[j] - e) / dist[j]
            if v @ d < cos_cone:
                continue
            near = pts[(np.linalg.norm(pts - pts[j], axis=1) < 10.0)] - pts[j]
            u = near.mean(axis=0)
            if np.linalg.norm(u) < 1.0 or (u / np.linalg.norm(u)) @ d < 0.0:
                continue
            best_c, best_s, best_q = cnd, float(zc.sum()), (int(pts[j, 0]), int(pts[j, 1]))
        if best_c > 0:
            _merge(mask, box, lab, stats, merged, best_c, (int(e[0]), int(e[1])), best_q)
            grew = True
    return grew


def _split_and_refine(grey, full, mm_per_px, prior_tip_px, p: SegmentParams, score, timings) -> WireDetection:
    h, w = grey.shape
    # resample the path every ~1.5 full-res px
    seg = np.linalg.norm(np.diff(full, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    m = max(3, int(s[-1] / 1.5) + 1)
    ss = np.linspace(0, s[-1], m)
    path = np.stack([np.interp(ss, s, full[:, 0]), np.interp(ss, s, full[:, 1])], axis=1)
    # path samples whose lateral profile would leave the image cannot be classified: cut
    # (the profile runs across the path, so a wire heading into the border keeps its end)
    nrm = _unit_normals(path, 3)
    ext = p.profile_half_full * np.abs(nrm) + 2.0 * np.abs(nrm[:, ::-1]) + 1.0   # (K, 2) x, y reach
    inner = np.nonzero((path[:, 0] >= ext[:, 0]) & (path[:, 1] >= ext[:, 1])
                       & (path[:, 0] <= w - 1 - ext[:, 0]) & (path[:, 1] <= h - 1 - ext[:, 1]))[0]
    if len(inner) < 3:
        return _not_found("tool only at the image border", timings, score, full)
    path = path[inner[0]:inner[-1] + 1]
    nrm = _unit_normals(path, 3)
    step = 0.5
    prof = _lateral_profiles(grey, np.ascontiguousarray(path), np.ascontiguousarray(nrm),
                             p.profile_half_full, step, 2.0)
    o_in = p.catheter_probe_mm / mm_per_px
    bgp = _profile_background(prof, step, max(o_in + 3.0, p.catheter_max_mm / 2 / mm_per_px + 1.5))
    cen, width, depth = _profile_stats(prof, step, bgp)
    depth_grey = depth.copy()
    ok = depth > 0
    cen = np.where(ok & (np.abs(cen) < 3.0), cen, 0.0)
    path = path + cen[:, None] * nrm          # sub-pixel centreline
    width_s = _median_filter_1d(width, 15)
    # catheter: still dark at a lateral offset (0.58 mm) beyond a thin wire's radius, inside
    # any catheter, on both sides (relative darkness, 1 - transmission, so the same catheter
    # reads the same over bone or lung)
    n = len(path)
    n_end = max(3, n // 5)
    off = (np.arange(prof.shape[1]) - prof.shape[1] // 2) * step
    ring_l = (off >= -o_in - 0.75) & (off <= -o_in + 0.75)
    ring_r = (off >= o_in - 0.75) & (off <= o_in + 0.75)
    dark = bgp - prof
    bg0 = np.maximum(bgp[:, bgp.shape[1] // 2], 1e-6)
    side = np.minimum(dark[:, ring_l].mean(1), dark[:, ring_r].mean(1)) / bg0
    depth = depth / bg0
    # a catheter end: its body is still dark at the probe (significantly, against the noise
    # of the probe signal); both ends -> the wire never leaves the catheter
    sig = 1.4826 * float(np.median(np.abs(np.diff(side)))) / np.sqrt(2.0) + 1e-9
    m = max(3, min(n_end, 12))

    # in attenuation (-log transmission) the ratio separates a catheter's wall from the
    # blurred edge of a thick, nearly opaque wire tip
    att_side = -np.log1p(-np.clip(side, 0.0, 0.99))
    att_depth = -np.log1p(-np.clip(depth, 1e-6, 0.99))
    rel = att_side / att_depth
    # ... or, for a thin opaque wire inside the catheter (its attenuation dominates), the
    # plain darkness ratio
    rel_dark = side / np.maximum(depth, 1e-6)
    is_cath = (rel > p.catheter_min_ratio) | (rel_dark > p.catheter_dark_ratio)

    def cath_end(sl):
        sv = side[sl]
        return (sv.mean() / (sig / np.sqrt(len(sv))) > p.catheter_step_t
                and float(np.mean(is_cath[sl])) > 0.5)

    e = 4 if n > 2 * m + 8 else 0           # skip the end samples (a tip's own end profile)
    s0, s1 = slice(e, e + m), slice(n - m - e, n - e)
    c0, c1 = cath_end(s0), cath_end(s1)
    # a catheter end is never thinner than the wire end: the thinner end is wire
    w0, w1 = float(np.median(width[s0])), float(np.median(width[s1]))
    if c0 and w0 < p.thin_end_ratio * w1:
        c0 = False
    if c1 and w1 < p.thin_end_ratio * w0:
        c1 = False
    edge = p.profile_half_full + 4.0
    # a catheter seen without its wire, both of the path's ends at the border: the tools run
    # on outside the image, and so does the tip beyond them
    out_of_view = max(_border_px(path[0], w, h), _border_px(path[-1], w, h)) < edge
    if c0 and c1:
        why = THROUGH if out_of_view else f"{CATHETER_ONLY} (both ends are catheter)"
        return WireDetection(False, np.full(2, np.nan), np.zeros((0, 2)), np.full(2, np.nan), np.full(2, np.nan),
                             path, float("nan"), score, why, timings)
    if c0 or c1:
        # the catheter tip: where the samples turn from catheter-like to wire-like
        cf = (is_cath if c0 else is_cath[::-1]).astype(np.float64)
        # the split k that best explains "catheter before, wire after" (robust to scattered
        # catheter-looking samples on the wire): min over k of #wire-like before + #catheter-like after
        before = np.concatenate([[0.0], np.cumsum(1.0 - cf)])
        after = np.concatenate([[0.0], np.cumsum(cf[::-1])])[::-1]
        k_split = int(np.argmin(before + after))
        if k_split < n and float(cf[k_split:].mean()) > p.wire_cath_fraction:
            # the wire's radio-opaque segment still inside the catheter reads partly wire-like:
            # the split lands inside the catheter; move it distally to where the rest is clean wire
            k_split = _clean_wire_start(cf, k_split, p.wire_cath_fraction,
                                        max(3, int(p.min_wire_mm / (1.5 * mm_per_px))))
        if k_split < n and float(cf[k_split:].mean()) > p.wire_cath_fraction:
            return WireDetection(False, np.full(2, np.nan), np.zeros((0, 2)), np.full(2, np.nan), np.full(2, np.nan),
                                 path, float("nan"), score, f"{CATHETER_ONLY} (no clean wire beyond it)",
                                 timings)
        flip = c1                                 # the catheter end is the base
        k0 = k_split
        has_cath = True
    elif float(np.median(width)) * mm_per_px > p.wire_max_fwhm_mm:
        return WireDetection(False, np.full(2, np.nan), np.zeros((0, 2)), np.full(2, np.nan), np.full(2, np.nan),
                             path, float("nan"), score,
                             THROUGH if out_of_view else f"{CATHETER_ONLY} (catheter-wide everywhere)", timings)
    else:                                         # no catheter seen: all wire
        has_cath, k0 = False, 0
        flip = _base_is_last(path, w, h, prior_tip_px, 15.0 / mm_per_px)
    if flip:
        path, width_s, nrm, depth_grey = path[::-1], width_s[::-1], -nrm[::-1], depth_grey[::-1]
    tool = path.copy()
    cath_tip = path[k0 - 1] if has_cath and k0 > 0 else np.full(2, np.nan)
    wire = path[k0:]
    wire_len_mm = float(np.linalg.norm(np.diff(wire, axis=0), axis=1).sum()) * mm_per_px if len(wire) > 1 else 0.0
    if len(wire) < 3 or wire_len_mm < p.min_wire_mm:
        return WireDetection(False, np.full(2, np.nan), np.zeros((0, 2)), np.full(2, np.nan), cath_tip, tool,
                             float("nan"), score, f"{CATHETER_ONLY} (wire not beyond its tip)", timings)
    wire_width = float(np.median(width_s[k0:]))
    tip, tdir, contrast = _refine_tip(grey, wire, wire_width)
    if not np.isfinite(tip).all():
        tip, contrast = wire[-1], 0.0
    if _border_px(tip, w, h) < edge and not _tip_ends_inside(
            tip, tdir, contrast, float(np.median(depth_grey[k0:][-8:])), w, h):
        # a tip at the border cannot be told from a wire that goes on outside the image,
        # unless the wire visibly ends, with background beyond it inside the image
        return WireDetection(False, np.full(2, np.nan), np.zeros((0, 2)), np.full(2, np.nan), cath_tip, tool,
                             float("nan"), score, AT_BORDER, timings)
    wire = np.concatenate([wire[:-1], tip[None]])
    return WireDetection(True, tip, wire, tdir, cath_tip, tool, wire_width, score, "", timings)


def _clean_wire_start(cf: np.ndarray, k: int, frac: float, min_n: int) -> int:
    """First index >= k after which at most `frac` of the samples of cf (1: catheter-like) are
    catheter-like, leaving >= min_n samples; k when there is none."""
    tail = np.cumsum(cf[::-1])[::-1]                  # catheter-like samples from i to the end
    cnt = np.arange(len(cf), 0, -1)
    ok = np.nonzero(tail[k:len(cf) - min_n + 1] <= frac * cnt[k:len(cf) - min_n + 1])[0]
    return k + int(ok[0]) if len(ok) else k


def _tip_ends_inside(tip, tdir, contrast: float, depth: float, w: int, h: int) -> bool:
    """A tip near the border is a real end: the background measured beyond it (up to 10 px
    along the axis, see `_refine_tip`) lies inside the image and the wire-to-background step
    is at least half the wire's lateral depth (grey levels)."""
    q = tip + 10.0 * tdir
    return bool(contrast > 0.5 * depth > 0 and 0.0 <= q[0] <= w - 1 and 0.0 <= q[1] <= h - 1)


def _refine_tip(grey: np.ndarray, wire: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Sub-pixel tip: the half-contrast crossing along the wire axis near the path end.
    Returns (tip (2,), unit direction (2,), wire-to-background step in grey levels; 0 when no
    crossing was found and the tip is the path end)."""
    # the axis: a line through the sub-pixel centreline just behind the end (the end
    # sample's own profile is biased), the search starts at the end projected onto it
    k = min(len(wire) - 1, 6)
    tdir = wire[-1] - wire[-1 - k]
    tdir /= max(np.linalg.norm(tdir), 1e-9)
    seg = wire[max(0, len(wire) - 6):max(1, len(wire) - 1)]
    if len(seg) >= 3:
        c = seg.mean(axis=0)
        _, _, vt = np.linalg.svd(seg - c)
        axis = vt[0] if vt[0] @ tdir > 0 else -vt[0]
        tdir = axis
        end = c + ((wire[-1] - c) @ axis) * axis
    else:
        end = wire[-1]
    nrm = np.array([-tdir[1], tdir[0]])
    lat = max(0.5, 0.25 * width)
    prof = _axial_profile(grey, end, tdir, nrm, -14.0, 10.0, 0.25, lat)
    sgrid = np.arange(len(prof)) * 0.25 - 14.0
    prof = np.convolve(np.pad(prof, 2, mode="edge"), np.ones(5) / 5, mode="valid")
    bg = np.median(prof[sgrid >= 5.0])
    wl = np.median(prof[(sgrid >= -10.0) & (sgrid <= -3.0)])
    if not bg > wl:
        return end, tdir, 0.0
    half = 0.5 * (bg + wl)
    # first crossing from dark (wire) to bright (background) moving distally from s = -3
    i3 = int(np.searchsorted(sgrid, -3.0))
    idx = np.nonzero(prof[i3:] >= half)[0]
    if not len(idx) or idx[0] == 0:
        return end, tdir, 0.0
    i = i3 + idx[0] - 1
    f = (half - prof[i]) / max(prof[i + 1] - prof[i], 1e-9)
    s_tip = sgrid[i] + 0.25 * float(np.clip(f, 0, 1))
    return end + s_tip * tdir, tdir, float(bg - wl)


def default_mm_per_px(width_px: int) -> float:
    """The default rig's pixel size at the isocentre, scaled to an image `width_px` wide."""
    mmpp, w0 = _default_rig_scale()
    return mmpp * w0 / float(width_px)


@lru_cache(maxsize=1)
def _default_rig_scale() -> tuple[float, int]:
    from navigator.imaging.carm import load_carm

    carm = load_carm()
    return carm.mm_per_px_at_isocentre, carm.detector_px[0]
