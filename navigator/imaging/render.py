"""Fluoroscopy renderer: anatomy + C-arm + tool polylines -> X-ray frame and ground truth.

Model (Beer-Lambert): counts = I0 exp(-A), A = background (soft tissue, spine, ribs)
+ mu_lumen * L_lumen (path length through the vessel mesh; contrast roadmap: a much larger
mu) + mu_wire * chord_wire + mu_cath * chord_cath. Then quantum noise (Gaussian
approximation of Poisson: counts + sqrt(counts) N(0,1)), detector blur (Gaussian), and an
automatic brightness gain to 8 or 16 bit. Tools dark on a bright background.

The path-length image is exact per pixel centre: the mesh is rasterised with signed,
perspective-correct depths (sum over exit faces minus entry faces), once per (anatomy, rig),
and cached with the background; per frame only the tools, noise and blur are computed.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass, field

import cv2
import numpy as np
from numba import njit

from navigator.anatomy.model import Anatomy
from navigator.errors import InputError
from navigator.imaging.carm import CArm, load_render_params


@dataclass(frozen=True)
class RenderTruth:
    """Ground truth of a rendered frame (pixels: col, row)."""

    tip_px: np.ndarray            # (2,) projected guidewire tip
    centerline_px: np.ndarray     # (N, 2) projected guidewire, base to tip
    mask: np.ndarray              # (H, W) bool: pixels the guidewire covers
    catheter_px: np.ndarray       # (M, 2) projected catheter, base to tip
    catheter_tip_px: np.ndarray   # (2,) (nan when there is no catheter)
    catheter_mask: np.ndarray     # (H, W) bool
    tip_visible: bool             # tip (its end cap) inside the image, beyond the catheter tip
    exposed_px: np.ndarray        # (K, 2) the part of the wire outside the catheter, base to tip
    mm_per_px: float              # at the isocentre


@dataclass
class _Scene:
    transmission: np.ndarray      # (H, W) float32 exp(-A_static)
    gain: float                   # counts/I0 -> grey level fraction
    pathlen: np.ndarray = field(repr=False)


# ---------------------------------------------------------------------------------------
# path length through the mesh
@njit(cache=True)
def _raster_signed_depth(uvz, faces, hand, out):
    h, w = out.shape
    for f in range(faces.shape[0]):
        i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
        x0, y0, z0 = uvz[i0, 0], uvz[i0, 1], uvz[i0, 2]
        x1, y1, z1 = uvz[i1, 0], uvz[i1, 1], uvz[i1, 2]
        x2, y2, z2 = uvz[i2, 0], uvz[i2, 1], uvz[i2, 2]
        if z0 <= 0 or z1 <= 0 or z2 <= 0:
            continue
        area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        if abs(area) < 1e-14:
            continue
        s = hand  # exit faces (+depth) vs entry faces (-depth), from the screen winding
        if area < 0:
            x1, y1, z1, x2, y2, z2 = x2, y2, z2, x1, y1, z1
            area = -area
            s = -hand
        xmin = max(int(math.ceil(min(x0, min(x1, x2)))), 0)
        xmax = min(int(math.floor(max(x0, max(x1, x2)))), w - 1)
        ymin = max(int(math.ceil(min(y0, min(y1, y2)))), 0)
        ymax = min(int(math.floor(max(y0, max(y1, y2)))), h - 1)
        if xmin > xmax or ymin > ymax:
            continue
        iz0, iz1, iz2 = 1.0 / z0, 1.0 / z1, 1.0 / z2
        # top-left rule bias so shared edges are counted once
        b0 = 0.0 if ((y2 - y1) < 0 or ((y2 - y1) == 0 and (x2 - x1) > 0)) else -1e-12
        b1 = 0.0 if ((y0 - y2) < 0 or ((y0 - y2) == 0 and (x0 - x2) > 0)) else -1e-12
        b2 = 0.0 if ((y1 - y0) < 0 or ((y1 - y0) == 0 and (x1 - x0) > 0)) else -1e-12
        for y in range(ymin, ymax + 1):
            for x in range(xmin, xmax + 1):
                w0 = (x2 - x1) * (y - y1) - (y2 - y1) * (x - x1)
                w1 = (x0 - x2) * (y - y2) - (y0 - y2) * (x - x2)
                w2 = (x1 - x0) * (y - y0) - (y1 - y0) * (x - x0)
                if w0 + b0 < 0 or w1 + b1 < 0 or w2 + b2 < 0:
                    continue
                if (w0 == 0 and b0 < 0) or (w1 == 0 and b1 < 0) or (w2 == 0 and b2 < 0):
                    continue
                iz = (w0 * iz0 + w1 * iz1 + w2 * iz2) / area
                out[y, x] += s / iz


def path_length_image(anatomy: Anatomy, carm: CArm) -> np.ndarray:
    """(H, W) float32 mm: length of each pixel-centre ray inside the closed vessel mesh."""
    src = carm.source_mm
    e = carm.basis
    rel = anatomy.vertices - src
    cam = rel @ e.T
    f = carm.focal_px
    cx, cy = carm.principal_px
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uvz = np.stack([cx + f * cam[:, 0] / z, cy + f * cam[:, 1] / z, z], axis=1)
    hand = float(np.sign(np.linalg.det(e)))   # projected winding * handedness = facing
    w, h = carm.detector_px
    out = np.zeros((h, w), dtype=np.float64)
    _raster_signed_depth(np.ascontiguousarray(uvz), anatomy.faces, hand, out)
    uu, vv = np.meshgrid(np.arange(w) - cx, np.arange(h) - cy)
    stretch = np.sqrt(1.0 + (uu ** 2 + vv ** 2) / f ** 2)      # ray length per unit depth
    return (np.abs(out) * stretch).astype(np.float32)


# ---------------------------------------------------------------------------------------
# background: chest soft tissue, lungs, spine, ribs (attenuation line integrals)
def background_attenuation(carm: CArm, params: dict, spine_x_mm: float | None = None) -> np.ndarray:
    """(H, W) float32: smooth chest attenuation with a spine and ribs (rendered at 1/4
    resolution, smoothed, upsampled). `spine_x_mm`: world x of the spine (default isocentre)."""
    w, h = carm.detector_px
    sw, sh = max(8, w // 4), max(8, h // 4)
    small = carm.scaled(sw / w)
    mmpp = small.mm_per_px_at_isocentre
    iso = np.asarray(carm.isocentre_mm)
    sx = iso[0] if spine_x_mm is None else spine_x_mm
    cu = small.project(np.array([[sx, iso[1], iso[2]]]))[0, 0]
    uu, vv = np.meshgrid(np.arange(sw, dtype=np.float64), np.arange(sh, dtype=np.float64))
    du = (uu - cu) * mmpp
    soft = params["soft_tissue_attenuation"]
    att = soft * (0.55 + 0.45 * np.exp(-(du / 140.0) ** 2))                    # thicker midline
    att += 0.15 * soft * np.exp(-((vv - 0.2 * sh) * mmpp / 120.0) ** 2)        # shoulders
    img = np.zeros((sh, sw), dtype=np.float32)
    half_w = 22.0 / mmpp
    step = 30.0 / mmpp
    top = -2 * step
    vert = np.zeros_like(img)
    k = 0
    while top < sh + step:
        c = (int(round(cu)), int(round(top + step / 2)))
        cv2.ellipse(vert, c, (int(half_w), int(0.4 * step)), 0, 0, 360, 1.0, -1)
        k += 1
        top += step
    ribs = np.zeros_like(img)
    for j in range(-2, 9):
        v0 = j * 28.0 / mmpp
        for side in (-1, 1):
            center = (int(round(cu + side * 10.0 / mmpp)), int(round(v0 + 40.0 / mmpp)))
            axes = (int(130.0 / mmpp), int(45.0 / mmpp))
            start, end = (190, 300) if side > 0 else (240, 350)
            cv2.ellipse(ribs, center, axes, 0 if side > 0 else 0, start - 10 if side > 0 else start + 10,
                        end, 1.0, max(1, int(9.0 / mmpp)))
    vert = cv2.GaussianBlur(vert, (0, 0), 3.0 / mmpp)
    ribs = cv2.GaussianBlur(ribs, (0, 0), 2.0 / mmpp)
    att = att + params["bone_attenuation"] * vert + params["rib_attenuation"] * ribs
    return cv2.resize(att.astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)


# ---------------------------------------------------------------------------------------
# tools
_SUB = np.array([[-0.25, -0.25], [0.25, -0.25], [-0.25, 0.25], [0.25, 0.25]])


@njit(cache=True)
def _draw_tube(buf, x_off, y_off, pts, rad, mmpp, flat_end, sub):
    """Max chord (mm) of a tube of radius rad (px) along pts (px) per sub-sample of buf
    (S, h, w) whose pixel (0, 0) is image pixel (x_off, y_off)."""
    ns, h, w = buf.shape
    n = pts.shape[0]
    for i in range(n - 1):
        ax, ay, bx, by = pts[i, 0], pts[i, 1], pts[i + 1, 0], pts[i + 1, 1]
        r = max(rad[i], rad[i + 1]) + 1.0
        x0 = max(int(math.floor(min(ax, bx) - r)) - x_off, 0)
        x1 = min(int(math.ceil(max(ax, bx) + r)) - x_off, w - 1)
        y0 = max(int(math.floor(min(ay, by) - r)) - y_off, 0)
        y1 = min(int(math.ceil(max(ay, by) + r)) - y_off, h - 1)
        dx, dy = bx - ax, by - ay
        l2 = dx * dx + dy * dy
        last = flat_end and i == n - 2
        for y in range(y0, y1 + 1):
            for x in range(x0, x1 + 1):
                for k in range(ns):
                    px = x + x_off + sub[k, 0]
                    py = y + y_off + sub[k, 1]
                    t = ((px - ax) * dx + (py - ay) * dy) / l2 if l2 > 0 else 0.0
                    if last and t > 1.0:
                        continue
                    if i == 0 and flat_end and t < 0.0:
                        continue
                    t = min(max(t, 0.0), 1.0)
                    ex = ax + t * dx - px
                    ey = ay + t * dy - py
                    d2 = ex * ex + ey * ey
                    rr = rad[i] + t * (rad[i + 1] - rad[i])
                    if d2 < rr * rr:
                        c = 2.0 * math.sqrt(rr * rr - d2) * (mmpp[i] + t * (mmpp[i + 1] - mmpp[i]))
                        if c > buf[k, y, x]:
                            buf[k, y, x] = c


def _tool_chord(carm: CArm, poly: np.ndarray, radius_mm: float, box: tuple[int, int, int, int]) -> np.ndarray:
    """(h, w) float32 mean chord (mm) over 2x2 sub-samples inside box (x0, y0, x1, y1)."""
    x0, y0, x1, y1 = box
    buf = np.zeros((4, y1 - y0, x1 - x0), dtype=np.float32)
    if len(poly) >= 2 and radius_mm > 0:
        px = carm.project(poly)
        mmpp = carm.mm_per_px_at(poly)
        ok = np.isfinite(px).all(1)
        if ok.all():
            _draw_tube(buf, x0, y0, np.ascontiguousarray(px), radius_mm / mmpp, np.ascontiguousarray(mmpp),
                       True, _SUB)
    return buf.mean(axis=0)


def _bbox(carm: CArm, polys, pad: float) -> tuple[int, int, int, int] | None:
    w, h = carm.detector_px
    pts = [carm.project(p) for p in polys if len(p) >= 2]
    if not pts:
        return None
    allp = np.concatenate(pts)
    allp = allp[np.isfinite(allp).all(1)]
    if not len(allp):
        return None
    x0 = int(max(0, np.floor(allp[:, 0].min() - pad)))
    y0 = int(max(0, np.floor(allp[:, 1].min() - pad)))
    x1 = int(min(w, np.ceil(allp[:, 0].max() + pad) + 1))
    y1 = int(min(h, np.ceil(allp[:, 1].max() + pad) + 1))
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1, y1


# ---------------------------------------------------------------------------------------
class FluoroRenderer:
    """Renders frames of one anatomy on one rig; caches the static parts per roadmap flag."""

    def __init__(self, anatomy: Anatomy | None, carm: CArm, params: dict | None = None,
                 spine_x_mm: float | None = None):
        self.anatomy = anatomy
        self.carm = carm
        self.params = dict(load_render_params() if params is None else params)
        self.spine_x_mm = spine_x_mm
        self._scenes: dict[bool, _Scene] = {}
        self._pathlen: np.ndarray | None = None
        self._background: np.ndarray | None = None

    @property
    def pathlen(self) -> np.ndarray:
        """(H, W) float32 mm path length through the lumen (computed once)."""
        if self._pathlen is None:
            w, h = self.carm.detector_px
            self._pathlen = (path_length_image(self.anatomy, self.carm) if self.anatomy is not None
                             else np.zeros((h, w), np.float32))
        return self._pathlen

    def scene(self, roadmap: bool) -> _Scene:
        if roadmap not in self._scenes:
            if self._background is None:
                self._background = background_attenuation(self.carm, self.params, self.spine_x_mm)
            mu = self.params["mu_roadmap_per_mm" if roadmap else "mu_lumen_per_mm"]
            att = self._background + np.float32(mu) * self.pathlen
            trans = np.exp(-att).astype(np.float32)
            gain = 0.45 / float(np.median(trans[::4, ::4]))
            self._scenes[roadmap] = _Scene(transmission=trans, gain=gain, pathlen=self.pathlen)
        return self._scenes[roadmap]

    def photons(self, noise) -> float:
        """Photons per pixel in air for a noise level name ('low', 'medium', 'high'), a number,
        or 0 / None for a noise-free frame."""
        if noise is None or noise == 0 or noise == "none":
            return 0.0
        if isinstance(noise, str):
            levels = self.params["photons_per_px"]
            if noise not in levels:
                raise InputError(f"unknown noise level {noise!r}; use one of {sorted(levels)} or photons per pixel")
            return float(levels[noise])
        return float(noise)

    def render(self, guidewire: np.ndarray | None, catheter: np.ndarray | None, wire_radius_mm: float,
               catheter_radius_mm: float, *, roadmap: bool = False, noise="medium", seed: int = 0,
               bits: int = 8) -> tuple[np.ndarray, RenderTruth]:
        """One frame: (H, W) uint8/uint16 image and its RenderTruth."""
        if bits not in (8, 16):
            raise InputError(f"bits must be 8 or 16, got {bits}")
        carm = self.carm
        w, h = carm.detector_px
        sc = self.scene(roadmap)
        gw = np.zeros((0, 3)) if guidewire is None else np.asarray(guidewire, dtype=np.float64).reshape(-1, 3)
        ct = np.zeros((0, 3)) if catheter is None else np.asarray(catheter, dtype=np.float64).reshape(-1, 3)
        signal = sc.transmission.copy()
        wire_mask = np.zeros((h, w), dtype=bool)
        cath_mask = np.zeros((h, w), dtype=bool)
        pad = 2.0 + max(wire_radius_mm, catheter_radius_mm) / carm.mm_per_px_at_isocentre * 2
        box = _bbox(carm, [gw, ct], pad)
        if box is not None:
            x0, y0, x1, y1 = box
            shaft, tip = split_opaque_tip(gw, float(self.params.get("guidewire_opaque_tip_mm", 0.0)))
            cw = _tool_chord(carm, shaft, wire_radius_mm, box)
            cwt = _tool_chord(carm, tip, wire_radius_mm, box)
            cc = _tool_chord(carm, ct, catheter_radius_mm, box)
            mu_tip = self.params.get("mu_guidewire_tip_per_mm", self.params["mu_guidewire_per_mm"])
            att = (self.params["mu_guidewire_per_mm"] * cw + mu_tip * cwt
                   + self.params["mu_catheter_per_mm"] * cc)
            cw = np.maximum(cw, cwt)
            signal[y0:y1, x0:x1] *= np.exp(-att).astype(np.float32)
            wire_mask[y0:y1, x0:x1] = cw > 0
            cath_mask[y0:y1, x0:x1] = cc > 0
        i0 = self.photons(noise)
        if i0 > 0:
            counts = signal * np.float32(i0)
            cv2.setRNGSeed(int(seed) & 0x7FFFFFFF)
            gauss = np.empty_like(counts)
            cv2.randn(gauss, 0.0, 1.0)
            signal = (counts + cv2.sqrt(counts) * gauss) / np.float32(i0)   # Poisson, Gaussian approx.
        sigma = float(self.params.get("detector_blur_px", 0.0))
        if sigma > 0:
            signal = cv2.GaussianBlur(signal, (0, 0), sigma)
        top = 255.0 if bits == 8 else 65535.0
        img = np.clip(signal * np.float32(sc.gain * top), 0, top)
        img = img.astype(np.uint8) if bits == 8 else img.astype(np.uint16)
        # the tip counts as visible only with its end cap inside the image: a wire cut off by
        # the border cannot be told from one running out of the image
        margin = wire_radius_mm / carm.mm_per_px_at_isocentre + 1.0
        return img, self._truth(gw, ct, wire_mask, cath_mask, margin)

    def _truth(self, gw, ct, wire_mask, cath_mask, margin_px: float = 0.0) -> RenderTruth:
        carm = self.carm
        w, h = carm.detector_px
        gpx = carm.project(gw) if len(gw) else np.zeros((0, 2))
        cpx = carm.project(ct) if len(ct) else np.zeros((0, 2))
        tip = gpx[-1] if len(gpx) else np.full(2, np.nan)
        ctip = cpx[-1] if len(cpx) else np.full(2, np.nan)
        exposed = exposed_wire(gw, ct) if len(gw) else np.zeros((0, 3))
        epx = carm.project(exposed) if len(exposed) else np.zeros((0, 2))
        m = margin_px
        inside = bool(len(gpx)) and m <= tip[0] <= w - 1 - m and m <= tip[1] <= h - 1 - m
        visible = inside and len(exposed) >= 2 and _arc_px(epx) > 3.0
        return RenderTruth(tip_px=tip, centerline_px=gpx, mask=wire_mask, catheter_px=cpx, catheter_tip_px=ctip,
                           catheter_mask=cath_mask, tip_visible=bool(visible), exposed_px=epx,
                           mm_per_px=carm.mm_per_px_at_isocentre)


def _arc_px(px: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(px, axis=0), axis=1).sum()) if len(px) > 1 else 0.0


def split_opaque_tip(guidewire: np.ndarray, tip_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """(shaft (N1,3), tip (N2,3)): the wire cut `tip_mm` of arc length before its tip (the
    two share the cut point); tip empty when tip_mm <= 0."""
    gw = np.asarray(guidewire, dtype=np.float64).reshape(-1, 3)
    if tip_mm <= 0 or len(gw) < 2:
        return gw, np.zeros((0, 3))
    seg = np.linalg.norm(np.diff(gw, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    cut = s[-1] - tip_mm
    if cut <= 0:
        return np.zeros((0, 3)), gw
    k = int(np.searchsorted(s, cut))          # first index beyond the cut
    f = (cut - s[k - 1]) / max(seg[k - 1], 1e-12)
    q = gw[k - 1] + f * (gw[k] - gw[k - 1])
    return np.vstack([gw[:k], q]), np.vstack([q, gw[k:]])


def exposed_wire(guidewire: np.ndarray, catheter: np.ndarray) -> np.ndarray:
    """(K, 3): the distal part of the guidewire beyond the catheter tip (the wire runs
    inside the catheter: the exposed part starts at the wire point nearest the catheter tip)."""
    gw = np.asarray(guidewire, dtype=np.float64).reshape(-1, 3)
    if len(catheter) < 2:
        return gw
    ctip = np.asarray(catheter)[-1]
    k = int(np.argmin(np.linalg.norm(gw - ctip, axis=1)))
    return gw[k:]


# one renderer per (anatomy, rig, params) so repeated render_frame calls reuse the cache
_RENDERERS: "weakref.WeakKeyDictionary[Anatomy, dict]" = weakref.WeakKeyDictionary()


def get_renderer(anatomy: Anatomy, carm: CArm, params: dict | None = None) -> FluoroRenderer:
    """The cached FluoroRenderer of (anatomy, carm) (default render parameters only)."""
    if params is not None:
        return FluoroRenderer(anatomy, carm, params)
    per = _RENDERERS.setdefault(anatomy, {})
    if carm not in per:
        per[carm] = FluoroRenderer(anatomy, carm)
    return per[carm]


def render_frame(anatomy: Anatomy, carm: CArm, guidewire: np.ndarray, catheter: np.ndarray,
                 wire_radius_mm: float, catheter_radius_mm: float, *, roadmap: bool = False,
                 noise="medium", seed: int = 0, bits: int = 8,
                 params: dict | None = None) -> tuple[np.ndarray, RenderTruth]:
    """Render one frame (see FluoroRenderer.render); the static image is cached per
    (anatomy, carm). noise: 'low' | 'medium' | 'high' | photons per pixel | None."""
    return get_renderer(anatomy, carm, params).render(
        guidewire, catheter, wire_radius_mm, catheter_radius_mm, roadmap=roadmap, noise=noise, seed=seed,
        bits=bits)


INCH_MM = 25.4
FRENCH_MM = 1.0 / 3.0


def wire_radius_from_inch(diameter_in: float) -> float:
    """Guidewire radius (mm) from its diameter in inches (0.014, 0.018, 0.035)."""
    return 0.5 * diameter_in * INCH_MM


def catheter_radius_from_french(french: float) -> float:
    """Catheter outer radius (mm) from its French size (1 F = 1/3 mm diameter)."""
    return 0.5 * french * FRENCH_MM
