"""The marker detector of the thesis (§3.2, Fig. 3.3–3.5, Algorithms 2–4).

- **Full scan** (Function 1), on the first frame and every ``rescan_every`` = 20 frames after:
  the grey frame binarised at α·T for α = 0.1, 0.2, …, 2.0, T the frame's mean intensity (the
  thesis's "average ink density"), ink = darker than the threshold; the markers found in every
  binarisation give regions of interest of 1.5 × the marker's area around each.
- **Region scan** (Function 2), on every frame: each region of interest binarised by Otsu's
  threshold; the markers in it found (Find_Squares); when none, a horizontal deblur and again;
  only a region holding exactly one marker counts; its distance from its apparent size, its id
  when it is nearer than ``max_distance`` = 5 m, and the region re-centred on it for the next
  frame.
- **Find_Squares / Is_A_VM**: OpenCV's contour tree (``RETR_TREE``); a contour is a marker's
  outer square when it is a convex quadrilateral and four nested levels below it are too — the
  boundaries of the three rings (ring 1 outside and inside, ring 2 outside and inside, ring 3
  outside) — all around one centre. RemoveFalse: their sides (square roots of their areas)
  must stand in the ratios of the printed marker, 14 : 12 : 10 : 8 : 6, within ``ratio_tol``.
- **Id** (Eq. 3.1): the region warped by the homography of the outer square onto the marker's
  own 16 units; each cell is ink when darker than the midpoint of ring 1 and the gap inside it.
- **Distance**: pinhole model, the outer square's side (14/16 of ``marker_size``) over the
  mean length of its two vertical edges (a wall marker's vertical edges stay vertical for a
  level camera, whatever the angle of view) gives the depth; along the centre's ray, the
  distance. The focal length comes from ``focal_px`` or the horizontal ``fov_deg``.

Markers are read upright (a level camera): corners are ordered from the image's top left.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from topocli.markers.pattern import CENTRE, RING_SIDES, UNITS, bits_id, cell_centres

# Sides of the five nested contours Is_A_VM checks, outermost first, in units.
NESTED_SIDES = (14, 12, 10, 8, 6)
RATIOS = np.array(NESTED_SIDES[1:], dtype=np.float64) / NESTED_SIDES[0]
OUTER_UNITS = NESTED_SIDES[0]  # the outer square's side in units
WARP_PX = 8  # pixels per unit of the canonical marker the id is read from
# A cell is ink below FILLED of the way from ring 1's ink (0) to the gap's paper (1): a cell's
# fill is narrower than a ring and, a few pixels wide, never renders as dark, while an empty
# cell's core is as light as the gap. Within AMBIGUOUS of FILLED a cell is not read.
FILLED = 0.7
AMBIGUOUS = 0.1
MIN_CONTRAST = 20  # grey levels between ring 1 and the gap inside it


@dataclass
class DetectorConfig:
    alphas: tuple[float, ...] = tuple(round(0.1 * k, 1) for k in range(1, 21))
    rescan_every: int = 20  # frames between full scans (the thesis resets its counter at 20)
    roi_scale: float = 1.5  # region of interest area / marker area (A_roi = 1.5 A_vm)
    max_distance: float = 5.0  # metres: farther markers are not read (dist < 5000 mm)
    marker_size: float = 0.4  # metres: the printed square, white margin included
    fov_deg: float = 90.0  # the camera's horizontal field of view (topocli's simulator's)
    focal_px: float | None = None  # overrides fov_deg
    min_side: float = 14.0  # pixels: smaller outer squares (1 unit < 1 px) are not tried
    # pixels: markers whose outer square has a shorter edge (seen small or at a grazing angle)
    # are found but not read — a cell under 3 pixels; on simulator renders every wrong id came
    # from markers below 2 pixels a unit
    min_read_side: float = 28.0
    ratio_tol: float = 0.2  # relative tolerance of each nested side ratio
    centre_tol: float = 0.15  # nested centres within this share of the outer side

    def __post_init__(self) -> None:
        if not self.alphas or min(self.alphas) <= 0:
            raise ValueError("alphas must be positive")
        if self.rescan_every < 1 or self.roi_scale < 1 or self.max_distance <= 0:
            raise ValueError("rescan_every >= 1, roi_scale >= 1 and max_distance > 0 required")
        if self.marker_size <= 0 or not 0 < self.fov_deg < 180:
            raise ValueError("marker_size > 0 and fov_deg in (0, 180) required")
        if self.focal_px is not None and self.focal_px <= 0:
            raise ValueError("focal_px must be > 0")

    def focal(self, width: int) -> float:
        if self.focal_px is not None:
            return float(self.focal_px)
        return 0.5 * width / math.tan(math.radians(self.fov_deg) / 2)


@dataclass
class Detection:
    """One marker: its id, the outer square's corners (x, y; top left, top right, bottom right,
    bottom left) in the frame, its centre and its distance from the camera in metres."""

    id: int
    corners: np.ndarray
    centre: tuple[float, float]
    distance: float
    side_px: float = 0.0

    def as_dict(self) -> dict:
        return {
            "id": self.id,
            "distance_m": round(self.distance, 3),
            "centre": [round(v, 1) for v in self.centre],
            "corners": [[round(float(v), 1) for v in c] for c in self.corners],
        }


@dataclass
class _Square:
    corners: np.ndarray  # 4 × 2 float, ordered
    side: float
    centre: np.ndarray
    error: float  # worst relative error of the nested ratios
    nested: list[np.ndarray]  # the ordered quads of the five nested contours, outermost first


def to_grey(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        return image.astype(np.uint8, copy=False)
    return cv2.cvtColor(np.ascontiguousarray(image[:, :, :3]), cv2.COLOR_RGB2GRAY)


def order_corners(quad: np.ndarray) -> np.ndarray:
    """Corners clockwise on screen from the one nearest the image's top left."""
    q = np.asarray(quad, dtype=np.float64).reshape(4, 2)
    c = q.mean(axis=0)
    q = q[np.argsort(np.arctan2(q[:, 1] - c[1], q[:, 0] - c[0]))]  # clockwise (y points down)
    return np.roll(q, -int(np.argmin(q.sum(axis=1))), axis=0)


def _quad(contour: np.ndarray) -> np.ndarray | None:
    peri = cv2.arcLength(contour, True)
    if peri <= 0:
        return None
    approx = cv2.approxPolyDP(contour, 0.06 * peri, True)
    if len(approx) != 4 or not cv2.isContourConvex(approx):
        return None
    return approx.reshape(4, 2)


def find_squares(ink: np.ndarray, cfg: DetectorConfig, offset=(0, 0)) -> list[_Square]:
    """Algorithms 3–4 + RemoveFalse on a binary image (ink = nonzero): each marker's outer
    square."""
    contours, hierarchy = cv2.findContours(ink, cv2.RETR_TREE, cv2.CHAIN_APPROX_SIMPLE)
    if hierarchy is None:
        return []
    hier = hierarchy[0]  # per contour: next, previous, first child, parent
    areas = np.array([abs(cv2.contourArea(c)) for c in contours])
    moments = [None] * len(contours)

    def centre(i: int) -> np.ndarray:
        if moments[i] is None:
            m = cv2.moments(contours[i])
            moments[i] = (
                np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]])
                if m["m00"]
                else contours[i].reshape(-1, 2).mean(axis=0)
            )
        return moments[i]

    depth = np.zeros(len(contours), dtype=np.int64)
    for i in range(len(contours)):
        p, d = hier[i][3], 0
        while p >= 0:
            d, p = d + 1, hier[p][3]
        depth[i] = d
    found = []
    for i, c in enumerate(contours):
        if areas[i] < cfg.min_side**2 or depth[i] % 2:  # an ink boundary, not a hole's
            continue
        quad = _quad(c)
        if quad is None:
            continue
        side0, c0 = math.sqrt(areas[i]), centre(i)
        chain, quads, j = [side0], [quad], i
        for ratio in RATIOS:
            nxt, child = None, hier[j][2]
            while child >= 0:  # the child on the chain: the right size, around the centre
                s = math.sqrt(areas[child])
                if (
                    abs(s / side0 - ratio) <= cfg.ratio_tol * ratio
                    and np.linalg.norm(centre(child) - c0) <= cfg.centre_tol * side0
                ):
                    q = _quad(contours[child])
                    if q is not None:
                        nxt = child
                        break
                child = hier[child][0]
            if nxt is None:
                break
            chain.append(math.sqrt(areas[nxt]))
            quads.append(q)
            j = nxt
        if len(chain) != len(NESTED_SIDES):
            continue
        err = float(np.max(np.abs(np.array(chain[1:]) / side0 - RATIOS) / RATIOS))
        nested = [order_corners(q) + offset for q in quads]
        found.append(_Square(nested[0], side0, c0 + offset, err, nested))
    return found


def _dedupe(squares: list[_Square]) -> list[_Square]:
    """One square per marker: among squares around one centre, the best-fitting one."""
    out: list[_Square] = []
    for sq in sorted(squares, key=lambda s: s.error):
        if all(np.linalg.norm(sq.centre - o.centre) > 0.3 * max(sq.side, o.side) for o in out):
            out.append(sq)
    return out


def marker_homography(nested: list[np.ndarray]) -> np.ndarray | None:
    """The homography from the marker's units to the frame, fitted to the corners of the outer
    boundaries of the three rings (14, 10 and 6 units). OpenCV traces a boundary through the
    centres of its outermost ink pixels, half a pixel inside the edge: each corner is moved
    half a pixel outwards (in x and in y) first. Holes are not used: a thin ring's hole is
    traced less cleanly."""
    src, dst = [], []
    for k, side in ((0, 14.0), (2, 10.0), (4, 6.0)):
        lo, hi = (UNITS - side) / 2, (UNITS + side) / 2
        src += [[lo, lo], [hi, lo], [hi, hi], [lo, hi]]
        dst += list(nested[k] + np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]]))
    h, _ = cv2.findHomography(np.float32(src), np.float32(dst), 0)
    return h


def read_id(grey: np.ndarray, nested: list[np.ndarray]) -> int | None:
    """Eq. 3.1 from the grey frame and the nested quads of a marker; None when the warped
    marker does not show ink on ring 1 and paper in the gap inside it, or when a cell is
    neither clearly ink nor clearly paper (no guess: a wrong id is worse than none)."""
    to_frame = marker_homography(nested)
    if to_frame is None:
        return None
    scale = np.diag([1.0 / WARP_PX, 1.0 / WARP_PX, 1.0])  # canonical pixels → units
    size = UNITS * WARP_PX
    warped = cv2.warpPerspective(
        grey, to_frame @ scale, (size, size), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    ).astype(float)

    def band(outer: float, inner: float) -> float:
        """Mean intensity between two centred squares (sides in units), each edge moved a
        quarter of the band's width inwards to stay clear of blur."""
        s = (outer - inner) / 8
        o0, o1 = ((UNITS + k * (outer - 2 * s)) / 2 * WARP_PX for k in (-1, 1))
        i0, i1 = ((UNITS + k * (inner + 2 * s)) / 2 * WARP_PX for k in (-1, 1))
        o0, o1, i0, i1 = (int(round(v)) for v in (o0, o1, i0, i1))
        region = warped[o0:o1, o0:o1].copy()
        region[i0 - o0 : i1 - o0, i0 - o0 : i1 - o0] = np.nan
        return float(np.nanmean(region))

    (ring_out, ring_in), (gap_in, _) = RING_SIDES[0], RING_SIDES[1]
    ink, paper = band(ring_out, ring_in), band(ring_in, gap_in)
    if not paper - ink > MIN_CONTRAST:  # no contrast: not a marker read the right way
        return None
    # The warp must put every ring on ink and every gap on paper, or the cells are misread.
    sides = [v for pair in RING_SIDES for v in pair]
    for k in range(2, len(sides) - 1):
        lv = (band(sides[k], sides[k + 1]) - ink) / (paper - ink)
        if (lv > 0.35) if k % 2 == 0 else (lv < 0.65):
            return None
    # Each cell by the mean of its core (the middle 30 % of its side, inside the printed fill).
    cell = (CENTRE[1] - CENTRE[0]) / 3
    r = max(1, int(round(0.15 * cell * WARP_PX)))
    level = np.zeros(9)
    for k, (x, y) in enumerate(cell_centres().reshape(9, 2)):
        cx, cy = int(round(x * WARP_PX)), int(round(y * WARP_PX))
        level[k] = warped[cy - r : cy + r + 1, cx - r : cx + r + 1].mean()
    level = (level - ink) / (paper - ink)  # 0 = ink, 1 = paper
    if np.any(np.abs(level - FILLED) < AMBIGUOUS):  # a cell neither ink nor paper: no guess
        return None
    bits = (level < FILLED).astype(np.uint8).reshape(3, 3)
    return bits_id(bits)


def marker_distance(corners: np.ndarray, shape, cfg: DetectorConfig) -> float:
    """Metres from the camera to the marker's centre (see the module's docstring)."""
    h, w = shape[:2]
    f = cfg.focal(w)
    tl, tr, br, bl = corners
    vertical = (np.linalg.norm(tl - bl) + np.linalg.norm(tr - br)) / 2
    depth = f * cfg.marker_size * OUTER_UNITS / UNITS / max(vertical, 1e-6)
    cx, cy = corners.mean(axis=0)
    return float(depth * math.hypot(1.0, (cx - w / 2) / f, (cy - h / 2) / f))


def _roi(sq: _Square, shape, scale: float) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1): a square of ``scale`` × the marker's area around its centre, inside the
    frame."""
    ext = np.ptp(sq.corners, axis=0).max()  # the marker's extent on screen
    half = math.sqrt(scale) * ext / 2 + 2
    h, w = shape[:2]
    x, y = sq.centre
    return (
        max(0, int(x - half)),
        max(0, int(y - half)),
        min(w, int(math.ceil(x + half))),
        min(h, int(math.ceil(y + half))),
    )


def _deblur(grey: np.ndarray) -> np.ndarray:
    """RemoveBlur: an unsharp mask along rows (the motion blur of a turning robot)."""
    soft = cv2.GaussianBlur(grey, (9, 1), 0)
    return cv2.addWeighted(grey, 2.0, soft, -1.0, 0)


@dataclass
class MarkerTracker:
    """Function 1 every ``rescan_every`` frames, Function 2 on every frame (Fig. 3.3)."""

    config: DetectorConfig = field(default_factory=DetectorConfig)
    rois: list[tuple[int, int, int, int]] = field(default_factory=list)
    frames: int = 0
    full_scans: int = 0

    def reset(self) -> None:
        self.rois, self.frames = [], 0

    def full_scan(self, grey: np.ndarray) -> list[tuple[int, int, int, int]]:
        """Function 1: every binarisation α·T, every marker in each, a region around each."""
        cfg = self.config
        t = float(grey.mean())
        squares = []
        for a in cfg.alphas:
            ink = (grey < a * t).astype(np.uint8)
            squares += find_squares(ink, cfg)
        return [_roi(sq, grey.shape, cfg.roi_scale) for sq in _dedupe(squares)]

    def region_scan(self, grey, rois) -> tuple[list[Detection], list[tuple[int, int, int, int]]]:
        """Function 2 (Algorithm 2): the markers in the regions and the regions for the next
        frame."""
        cfg = self.config
        detections, next_rois = [], []
        for x0, y0, x1, y1 in dict.fromkeys(rois):
            crop = grey[y0:y1, x0:x1]
            if crop.size == 0 or min(crop.shape) < 8:
                continue
            squares = []
            for img in (crop, None):
                if img is None:
                    img = _deblur(crop)
                _, ink = cv2.threshold(img, 0, 1, cv2.THRESH_BINARY_INV + cv2.THRESH_OTSU)
                squares = _dedupe(find_squares(ink, cfg, offset=(x0, y0)))
                if squares:
                    break
            if len(squares) != 1:  # one marker per region, as the thesis requires
                continue
            sq = squares[0]
            dist = marker_distance(sq.corners, grey.shape, cfg)
            edges = np.linalg.norm(sq.corners - np.roll(sq.corners, 1, axis=0), axis=1)
            if dist >= cfg.max_distance or edges.min() < cfg.min_read_side:
                continue
            mid = read_id(grey, sq.nested)
            if mid is None:
                continue
            if any(np.linalg.norm(np.subtract(d.centre, sq.centre)) < sq.side for d in detections):
                continue  # two overlapping regions found the same marker
            detections.append(
                Detection(
                    mid, sq.corners, (float(sq.centre[0]), float(sq.centre[1])), dist, sq.side
                )
            )
            next_rois.append(_roi(sq, grey.shape, cfg.roi_scale))
        return detections, next_rois

    def __call__(self, image: np.ndarray) -> list[Detection]:
        grey = to_grey(image)
        if self.frames % self.config.rescan_every == 0:
            self.rois = self.full_scan(grey)
            self.full_scans += 1
        detections, self.rois = self.region_scan(grey, self.rois)
        self.frames += 1
        return detections


def detect_markers(image: np.ndarray, config: DetectorConfig | None = None) -> list[Detection]:
    """Every marker in one image: a full scan, then the region scan of its regions."""
    return MarkerTracker(config or DetectorConfig())(image)
