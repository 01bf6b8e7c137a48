"""Guidewire segmentation: frame -> ordered wire centerline (base to tip) and tip pixel.

Classical pipeline (budget: a few ms per 1024 x 1024 frame, one core):
1. grey float, downscale to a working size (~512 px), sqrt (variance-stabilises quantum
   noise), Gaussian smoothing;
2. a two-sided ridge filter (8 directions o, |o| ~ 2 px, cv2 min/max):
   max_o min(G(p + o), G(p - o)) - G(p): a dark line must be darker than BOTH sides, which
   rejects the edges of bones and of contrast-filled vessels; normalised by a robust noise
   estimate;
3. hysteresis threshold, connected components, the strongest long component is the tool
   (wire, possibly inside a catheter);
4. skeleton + longest geodesic path (numba BFS) -> ordered pixels;
5. on the full-resolution image: lateral profiles along the path (background: a quadratic
   fitted to their outer parts, so a contrast-filled vessel's own profile cancels) give a
   sub-pixel centreline, the FWHM, and the relative darkness at 0.58 mm beside the path
   (inside any catheter >= 4 F, beyond a thin wire): a path end still dark there (t-test
   against the profile noise, and >= 18 % of the centre darkness, and not thinner than the
   other end) is the catheter; both ends catheter, or a catheter-wide path -> "not found";
   the wire runs from the last catheter-dark sample (moved distally past a partly wire-like
   stretch: the radio-opaque wire segment inside the catheter) to the other end, whose tip is refined
   to sub-pixel by the half-contrast crossing along the wire axis. Without a catheter the
   base is the end entering from the image border, else the end away from the prior tip.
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
    trim_fraction: float = 0.4      # path ends weaker than this fraction of their neighbourhood: cut
    catheter_max_mm: float = 2.4    # widest catheter expected (7 F): the background lies beyond
    profile_half_full: float = 14.0 # lateral profile half-length (full-res px)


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


# integer offsets of about 2 px in 8 directions (0 .. 157.5 deg)
_OFFSETS = ((2, 0), (2, 1), (2, 2), (1, 2), (0, 2), (-1, 2), (-2, 2), (-2, 1))


def ridge_response(g: np.ndarray) -> np.ndarray:
    """(H, W) float32 two-sided dark-line response of a smoothed image:
    max over 8 directions o of min(g(p + o), g(p - o)) - g(p), clamped at 0 (0 at the border)."""
    h, w = g.shape
    b = 2
    c = g[b:h - b, b:w - b]
    best = None
    for dx, dy in _OFFSETS:
        m = cv2.min(g[b + dy:h - b + dy, b + dx:w - b + dx], g[b - dy:h - b - dy, b - dx:w - b - dx])
        best = m if best is None else cv2.max(best, m)
    out = np.zeros_like(g)
    out[b:h - b, b:w - b] = cv2.max(cv2.subtract(best, c), 0.0)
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
def _lateral_profiles(img, pts, nrm, half, step, along):
    """(K, S) samples of img across the path: pts (K,2) x,y, unit normals (K,2); each sample
    averaged over +-along px along the tangent."""
    k = pts.shape[0]
    s = int(2 * half / step) + 1
    out = np.empty((k, s), np.float64)
    for i in range(k):
        tx, ty = -nrm[i, 1], nrm[i, 0]
        for j in range(s):
            o = -half + j * step
            x = pts[i, 0] + o * nrm[i, 0]
            y = pts[i, 1] + o * nrm[i, 1]
            acc = 0.0
            for a in (-along, -0.5 * along, 0.0, 0.5 * along, along):
                acc += _bilinear(img, x + a * tx, y + a * ty)
            out[i, j] = acc / 5.0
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
    sub = g[4:-4:3, 4:-4:3]
    lap = sub[1:-1, 2:] + sub[1:-1, :-2] - 2.0 * sub[1:-1, 1:-1]
    return float(1.4826 * np.median(np.abs(lap))) + 1e-6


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
    profile, or a brightness gradient, is not mistaken for the tool)."""
    k, s = prof.shape
    off = (np.arange(s) - s // 2) * step
    out = np.abs(off) >= inner
    A = np.stack([np.ones(out.sum()), off[out], off[out] ** 2], axis=1)
    proj = np.stack([np.ones(s), off, off ** 2], axis=1) @ np.linalg.pinv(A)   # (S, n_out), small
    return prof[:, out] @ proj.T


def _profile_stats(prof: np.ndarray, step: float, bg: np.ndarray):
    """Per profile: (offset of the dark centroid px, FWHM px, depth) against background bg."""
    k, s = prof.shape
    dark = bg - prof
    mid = s // 2
    core = slice(mid - int(2.5 / step), mid + int(2.5 / step) + 1)
    depth = dark[:, core].max(axis=1)
    half = dark >= 0.5 * np.maximum(depth, 1e-9)[:, None]
    # contiguous run through the centre only (noise dips elsewhere do not count)
    left = np.cumprod(half[:, mid::-1], axis=1).sum(1)
    right = np.cumprod(half[:, mid:], axis=1).sum(1)
    width = np.maximum(left + right - 1, 0) * step
    idx = np.arange(s)[None, :]
    run = (idx > mid - left[:, None]) & (idx < mid + right[:, None])
    off = (np.arange(s) - mid) * step
    wgt = np.clip(dark, 0, None) * run
    cen = (wgt * off).sum(1) / np.maximum(wgt.sum(1), 1e-9)
    return cen, width, depth


def _base_is_last(path: np.ndarray, w: int, h: int, prior_tip_px, near_px: float) -> bool:
    """Without a catheter: the base is the end entering from the image border; else the end
    farther from the prior tip (when the prior is near one end); else the end nearer a border."""
    def border(q):
        return min(q[0], q[1], w - 1 - q[0], h - 1 - q[1])
    b0, b1 = border(path[0]), border(path[-1])
    if min(b0, b1) < 48.0 and max(b0, b1) > 3.0 * min(b0, b1) + 24.0:
        return b1 < b0
    if prior_tip_px is not None and np.isfinite(prior_tip_px).all():
        pr = np.asarray(prior_tip_px, dtype=np.float64)
        d0, d1 = np.linalg.norm(path[0] - pr), np.linalg.norm(path[-1] - pr)
        if min(d0, d1) < near_px:
            return d0 < d1
    return b1 < b0


def _median_filter_1d(v: np.ndarray, k: int) -> np.ndarray:
    if len(v) < 3:
        return v
    k = min(k | 1, (len(v) // 2) * 2 - 1 if len(v) % 2 == 0 else len(v))
    pad = np.pad(v, k // 2, mode="edge")
    win = np.lib.stride_tricks.sliding_window_view(pad, k)
    return np.median(win, axis=1)


def segment_wire(image: np.ndarray, mm_per_px: float | None = None, *, prior_tip_px=None,
                 params: SegmentParams = SegmentParams()) -> WireDetection:
    """Find the guidewire in one frame (dark tools on a brighter background).

    image: (H, W) or (H, W, 3|4), 8/16-bit or float. mm_per_px: pixel size at the anatomy
    (mm); default: the default rig's isocentre pixel scaled to this image width.
    prior_tip_px: (2,) expected tip (e.g. the tracker's prediction) to choose the tip end
    when the image alone cannot. Returns WireDetection (found False with a reason).
    """
    t0 = time.perf_counter()
    grey = to_grey(image)
    h, w = grey.shape
    if mm_per_px is None:
        mm_per_px = default_mm_per_px(w)
    p = params
    scale = min(1.0, p.work_px / max(h, w))
    if scale < 1.0:
        small = cv2.resize(grey, (max(16, round(w * scale)), max(16, round(h * scale))),
                           interpolation=cv2.INTER_AREA)
    else:
        small = grey
    sx, sy = small.shape[1] / w, small.shape[0] / h
    work_mmpp = mm_per_px / sx
    g = cv2.sqrt(np.maximum(small, 0))
    g = cv2.GaussianBlur(g, (0, 0), p.smooth_sigma)
    sigma = _noise_scale(g)
    z = ridge_response(g) * np.float32(1.0 / sigma)
    t1 = time.perf_counter()
    low = (z > p.z_low).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(low, connectivity=8)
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
        if not _link_near(comp_full, box, lab, stats, z, ends, merged, p):
            break
    mean_z = float(z[sl][comp].mean())
    t3 = time.perf_counter()
    timings = {"ridge": (t1 - t0) * 1e3, "label": (t2 - t1) * 1e3, "path": (t3 - t2) * 1e3}
    if len(path_rc) < 3:
        return _not_found("tool too short", timings, mean_z)
    path_w = np.stack([path_rc[:, 1] + x0, path_rc[:, 0] + y0], axis=1).astype(np.float64)
    path_w = _trim_weak_ends(path_w, cv2.dilate(z, np.ones((3, 3), np.uint8)), p.trim_fraction)
    length_mm = float(np.linalg.norm(np.diff(path_w, axis=0), axis=1).sum()) * work_mmpp
    full = np.stack([(path_w[:, 0] + 0.5) / sx - 0.5, (path_w[:, 1] + 0.5) / sy - 0.5], axis=1)
    if length_mm < p.min_length_mm:
        return _not_found(f"tool only {length_mm:.1f} mm long", timings, mean_z, full)
    det = _split_and_refine(grey, full, mm_per_px, prior_tip_px, p, mean_z, timings)
    timings["refine"] = (time.perf_counter() - t3) * 1e3
    timings["total"] = (time.perf_counter() - t0) * 1e3
    return det


def _trim_weak_ends(path: np.ndarray, zmax: np.ndarray, frac: float, window: int = 25) -> np.ndarray:
    """Drop path ends whose ridge response is below `frac` of the strongest running median
    over the `window` points next to that end (spurs into noise or vessel edges)."""
    if len(path) < 8:
        return path
    zp = zmax[path[:, 1].astype(int), path[:, 0].astype(int)]
    med = _median_filter_1d(zp, 5)
    lo, hi = 0, len(path)
    ref_hi = med[max(0, hi - window):hi].max()
    while hi - lo > 4 and med[hi - 1] < frac * ref_hi:
        hi -= 1
    ref_lo = med[lo:lo + window].max()
    while hi - lo > 4 and med[lo] < frac * ref_lo:
        lo += 1
    return path[lo:hi]


def _link_near(mask, box, lab, stats, z, ends, merged, p: SegmentParams, radius: int = 20) -> bool:
    """Join into `mask` (in place, `box` grown) the strongest component with a pixel within
    `radius` px of each end point (bridged by a straight line): a wire broken by a low-contrast
    gap (e.g. where it leaves the catheter) stays one path. True when something was joined."""
    h, w = lab.shape
    grew = False
    for e in ends:
        x0, x1 = max(0, e[0] - radius), min(w, e[0] + radius + 1)
        y0, y1 = max(0, e[1] - radius), min(h, e[1] + radius + 1)
        win = lab[y0:y1, x0:x1]
        best_c, best_s, best_q = -1, 0.0, None
        for cnd in np.unique(win):
            cnd = int(cnd)
            if cnd == 0 or cnd in merged or stats[cnd, cv2.CC_STAT_AREA] < 6:
                continue
            cx, cy, cw, ch = stats[cnd, :4]
            zc = z[cy:cy + ch, cx:cx + cw][lab[cy:cy + ch, cx:cx + cw] == cnd]
            if zc.max() < p.z_high:
                continue
            if zc.sum() > best_s:
                wy, wx = np.nonzero(win == cnd)
                k = np.argmin((wx + x0 - e[0]) ** 2 + (wy + y0 - e[1]) ** 2)
                best_c, best_s, best_q = cnd, float(zc.sum()), (int(wx[k] + x0), int(wy[k] + y0))
        if best_c > 0:
            cx, cy, cw, ch = stats[best_c, :4]
            mask[cy:cy + ch, cx:cx + cw] |= (lab[cy:cy + ch, cx:cx + cw] == best_c).astype(np.uint8)
            cv2.line(mask, e, best_q, 1, 1)
            box[:] = [min(box[0], cx, e[0]), min(box[1], cy, e[1]), max(box[2], cx + cw, e[0] + 1),
                      max(box[3], cy + ch, e[1] + 1)]
            merged.add(best_c)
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
    # path ends closer to the image border than a lateral profile cannot be classified: cut
    bd = np.minimum.reduce([path[:, 0], path[:, 1], w - 1 - path[:, 0], h - 1 - path[:, 1]])
    inner = np.nonzero(bd >= p.profile_half_full + 1.0)[0]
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
    if c0 and c1:
        return WireDetection(False, np.full(2, np.nan), np.zeros((0, 2)), np.full(2, np.nan), np.full(2, np.nan),
                             path, float("nan"), score, "only catheter visible (both ends are catheter)", timings)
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
                                 path, float("nan"), score, "only catheter visible (no clean wire beyond it)",
                                 timings)
        flip = c1                                 # the catheter end is the base
        k0 = k_split
        has_cath = True
    elif float(np.median(width)) * mm_per_px > p.wire_max_fwhm_mm:
        return WireDetection(False, np.full(2, np.nan), np.zeros((0, 2)), np.full(2, np.nan), np.full(2, np.nan),
                             path, float("nan"), score, "only catheter visible (catheter-wide everywhere)", timings)
    else:                                         # no catheter seen: all wire
        has_cath, k0 = False, 0
        flip = _base_is_last(path, w, h, prior_tip_px, 15.0 / mm_per_px)
    if flip:
        path, width_s, nrm = path[::-1], width_s[::-1], -nrm[::-1]
    tool = path.copy()
    cath_tip = path[k0 - 1] if has_cath and k0 > 0 else np.full(2, np.nan)
    wire = path[k0:]
    wire_len_mm = float(np.linalg.norm(np.diff(wire, axis=0), axis=1).sum()) * mm_per_px if len(wire) > 1 else 0.0
    if len(wire) < 3 or wire_len_mm < p.min_wire_mm:
        return WireDetection(False, np.full(2, np.nan), np.zeros((0, 2)), np.full(2, np.nan), cath_tip, tool,
                             float("nan"), score, "only catheter visible (wire not beyond its tip)", timings)
    wire_width = float(np.median(width_s[k0:]))
    tip, tdir = _refine_tip(grey, wire, wire_width)
    if not np.isfinite(tip).all():
        tip = wire[-1]
    if min(tip[0], tip[1], w - 1 - tip[0], h - 1 - tip[1]) < p.profile_half_full + 4.0:
        # a tip at the border cannot be told from a wire that goes on outside the image
        return WireDetection(False, np.full(2, np.nan), np.zeros((0, 2)), np.full(2, np.nan), cath_tip, tool,
                             float("nan"), score, "tip at the image border", timings)
    wire = np.concatenate([wire[:-1], tip[None]])
    return WireDetection(True, tip, wire, tdir, cath_tip, tool, wire_width, score, "", timings)


def _clean_wire_start(cf: np.ndarray, k: int, frac: float, min_n: int) -> int:
    """First index >= k after which at most `frac` of the samples of cf (1: catheter-like) are
    catheter-like, leaving >= min_n samples; k when there is none."""
    tail = np.cumsum(cf[::-1])[::-1]                  # catheter-like samples from i to the end
    cnt = np.arange(len(cf), 0, -1)
    ok = np.nonzero(tail[k:len(cf) - min_n + 1] <= frac * cnt[k:len(cf) - min_n + 1])[0]
    return k + int(ok[0]) if len(ok) else k


def _refine_tip(grey: np.ndarray, wire: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel tip: the half-contrast crossing along the wire axis near the path end."""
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
        return end, tdir
    half = 0.5 * (bg + wl)
    # first crossing from dark (wire) to bright (background) moving distally from s = -3
    i3 = int(np.searchsorted(sgrid, -3.0))
    idx = np.nonzero(prof[i3:] >= half)[0]
    if not len(idx) or idx[0] == 0:
        return end, tdir
    i = i3 + idx[0] - 1
    f = (half - prof[i]) / max(prof[i + 1] - prof[i], 1e-9)
    s_tip = sgrid[i] + 0.25 * float(np.clip(f, 0, 1))
    return end + s_tip * tdir, tdir


def default_mm_per_px(width_px: int) -> float:
    """The default rig's pixel size at the isocentre, scaled to an image `width_px` wide."""
    mmpp, w0 = _default_rig_scale()
    return mmpp * w0 / float(width_px)


@lru_cache(maxsize=1)
def _default_rig_scale() -> tuple[float, int]:
    from navigator.imaging.carm import load_carm

    carm = load_carm()
    return carm.mm_per_px_at_isocentre, carm.detector_px[0]
