"""Where the demo's object and destination are now, from the camera's images (what retargeting needs at inference).

No learning and no object model: the demo says where its hand closed (the grasp point G) and where it opened again
(the release point R), in the robot's frame. The camera's calibration (a [3, 4] projection, what a robot declares
for each camera) puts G in the demo's first frame, where the object still stood; the patch around it is the object's
appearance. Normalized cross-correlation finds that patch in the current frame; the best match, back-projected onto
the horizontal plane through G, is where the object is now. The destination likewise, with a larger patch around R's
foot. So it works for objects no training saw, as long as the object looks the same and is visible from the start.

Limits, measured in docs/RESULTS.md "Objects moved": a pixel of a 64 px LIBERO agentview is 1.3-2 cm on the table;
two identical objects (LIBERO-Spatial's two black bowls) are told apart by how much each match looks as if it stood
still since the demo (STATIC_*) and a mild preference for the one nearest the demo's position (NEAR_WEIGHT).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..robots import JointLayout, Layout

# the patch around the grasp point: 7 px across at LIBERO's 64 px. With the soft still-standing rule and the metric
# search radius below, objects moved 10 cm are found within 2 cm in 71/77 of held-out first frames against 66/77 at
# 5 px (0.03), 5 cm 73/79 against 74/79 (init 20-39, move seed 11, none tuned on), and the estimates are finer
# (tomato sauce at 10 cm: median error 0.7 cm against 0.8): docs/RESULTS.md "Objects moved"
OBJECT_RADIUS_M = 0.035
DESTINATION_RADIUS_M = 0.07  # around the release point's foot: a basket's or a plate's inner part
SEARCH_RADIUS_M = 0.30  # how far from the demo's position the object is looked for
NEAR_WEIGHT = 0.5  # correlation given up per metre from the demo's position (identical objects: the nearer)
STILL_M = 0.025  # LIBERO's layouts move every object this much: within it, a patch "stood still" since the demo
# Where the demo's object stood in its first frame, by what the demo took away (its first against its last frame),
# within REFINE_RADIUS_M of where the calibration projects the grasp point, unless the projection's own window
# changed at least REFINE_KEEP of the most: a calibration off by a few degrees cuts the patch beside the object.
# On the held-out tasks' first frames (init 0-19, move seed 7, object moved 10 cm; localize_proxy.py --calib-noise),
# within 2 cm: exact calibration 63/72 with and without; off 2 deg / 2 cm 68/72 against 45/72; 4 deg / 4 cm 54/72
# against 7/72; 1 deg / 1 cm 54/72 against 57/72 (KEEP 0.7: 58/72 exact, a loss; KEEP 0: never refined)
REFINE_RADIUS_M = 0.06
REFINE_KEEP = 0.5
# The destination's patch likewise, by where the demo put the object (1; 0: only the object's). Destination moved
# 10 cm, within 2 cm, on init 0-19 / move seed 7 where it was chosen: exact 74/80 against 72/80, 2 deg / 2 cm 43/80
# against 41/80, 4 deg / 4 cm 36/80 against 30/80; on init 40-49 / seed 13: 36/40 against 35/40, 20/40 against
# 18/40, 18/40 against 17/40 (docs/calibration/destination_proxy_*.md). The plate tasks' destination is still lost
# under a calibration error (0/20 at 2 deg / 2 cm, 22-25 cm off): not solved by this.
REFINE_DESTINATION = 1
STATIC_NCC = 0.5  # a window more like the demo's around the same place than this may have stood still ...
STATIC_WEIGHT = 0.5  # ... and gives up this much correlation per unit of likeness above it, away from the demo's
# object (a hard rule, 0.5 off above 0.85, missed LIBERO's second black bowl, whose window also shows its moved
# twin and the plate: 0.59-0.85 alike): 5 cm 74/79 within 2 cm against 69/79, 10 cm 65/77 against 62/77, 15 cm
# 60/77 against 56/77 (held-out first frames, init 20-39, move seed 11, none tuned on)


@dataclass(frozen=True)
class Camera:
    """A pinhole camera: `projection` [3, 4] maps robot-frame points (homogeneous) to pixels (u right, v down; pixel
    i spans [i, i + 1), so the image's centre is (W/2, H/2)) of the image as sent, `size` (H, W)."""

    projection: np.ndarray
    size: tuple[int, int]

    def project(self, points: np.ndarray) -> np.ndarray:
        """[..., 3] -> [..., 2] pixels."""
        h = np.asarray(points, np.float64) @ self.projection[:, :3].T + self.projection[:, 3]
        return h[..., :2] / h[..., 2:3]

    def on_plane(self, uv: np.ndarray, z: float) -> np.ndarray:
        """The points [..., 3] on the horizontal plane at height z that pixels uv [..., 2] see."""
        uv = np.asarray(uv, np.float64)
        m, t = self.projection[:, :3], self.projection[:, 3]
        # u (row 2 . X) = row 0 . X and v likewise, with X = (x, y, z): two equations in x, y
        a = np.stack([m[0] - uv[..., :1] * m[2], m[1] - uv[..., 1:] * m[2]], axis=-2)  # [..., 2, 3]
        b = -(t[:2] - uv * t[2]) - a[..., 2] * z
        xy = np.linalg.solve(a[..., :2], b[..., None])[..., 0]
        return np.concatenate([xy, np.full(xy.shape[:-1] + (1,), float(z))], axis=-1)

    def pixels_per_m(self, point: np.ndarray) -> float:
        """How many pixels a metre sideways spans at `point` (for patch sizes)."""
        p = np.asarray(point, np.float64)
        return float(np.linalg.norm(self.project(p + [0.0, 0.01, 0.0]) - self.project(p)) * 100)


def demo_points(state: np.ndarray, actions: np.ndarray,
                layout: Layout) -> tuple[np.ndarray, np.ndarray] | None:
    """(grasp point, release point) [3] each: the hand (the layout's hand_pos dims) where the demo first closed the
    gripper (its gripper_action, gripper_closes) and where it next opened it (the demo's end if never); None for a
    demo that never closes. `layout`: the checkpoint's (ModelConfig.robot). A joint robot's: its grasping arm's
    gripper frame there, from the robot's kinematics (retarget/joints.py)."""
    if isinstance(layout, JointLayout):
        from .joints import grasp_points, kinematics_of

        return grasp_points(actions, layout, kinematics_of(layout.name))
    shut = layout.closed(np.asarray(actions)[:, layout.gripper_action])
    closed = np.flatnonzero(shut)
    if len(closed) == 0:
        return None
    c = int(closed[0])
    opened = np.flatnonzero(~shut[c:])
    r = c + int(opened[0]) if len(opened) else len(shut) - 1
    hand = np.asarray(state, np.float64)[:, list(layout.hand_pos)]
    return hand[min(c, len(hand) - 1)], hand[min(r, len(hand) - 1)]


def _weights(h: int, w: int) -> np.ndarray:
    """[h, w] Gaussian weights (sigma: a third of the patch), summing to 1: the middle of a patch, where the object
    is, counts more than its border, where the background or a neighbour is."""
    y, x = np.mgrid[:h, :w]
    g = np.exp(-(((y - (h - 1) / 2) / (h / 3)) ** 2 + ((x - (w - 1) / 2) / (w / 3)) ** 2) / 2)
    return g / g.sum()


def _ncc_map(template: np.ndarray, image: np.ndarray) -> np.ndarray:
    """Weighted normalized cross-correlation (`_weights`) of template [h, w, C] at every valid offset of image
    [H, W, C] -> [H-h+1, W-w+1], colour channels pooled (objects differ by colour more than by shape at this size)."""
    from numpy.lib.stride_tricks import sliding_window_view

    h, w = template.shape[:2]
    wt = _weights(h, w)
    t = np.moveaxis(template, -1, 0)  # [C, h, w]
    t = (t - (t * wt).sum((-2, -1), keepdims=True)) * np.sqrt(wt)
    windows = sliding_window_view(image, (h, w), axis=(0, 1))  # [H', W', C, h, w]
    windows = (windows - (windows * wt).sum((-2, -1), keepdims=True)) * np.sqrt(wt)
    num = (windows * t).sum((-3, -2, -1))
    den = np.sqrt((windows ** 2).sum((-3, -2, -1)) * (t ** 2).sum()) + 1e-9
    return num / den


def _windows(image: np.ndarray, h: int, w: int) -> np.ndarray:
    """[H-h+1, W-w+1, h*w*C] every h x w window of image [H, W, C], centred (mean removed per channel) and scaled
    to unit norm: dot products of two such are normalized cross-correlations."""
    from numpy.lib.stride_tricks import sliding_window_view

    win = sliding_window_view(image, (h, w), axis=(0, 1))  # [H', W', C, h, w]
    win = win - win.mean((-2, -1), keepdims=True)
    win = win.reshape(*win.shape[:2], -1)
    return win / (np.linalg.norm(win, axis=-1, keepdims=True) + 1e-9)


def _static(demo: np.ndarray, now: np.ndarray, h: int, w: int, reach: int,
            inside: np.ndarray | None = None) -> np.ndarray:
    """[H', W'] how well each window of `now` matches the demo's image within `reach` pixels of the same place: high
    where something stood still (an identical object that did not move is not the one that did). Only the windows
    in the bounding box of `inside` ([H', W'] bool: where the search looks) are computed, the rest are -1: at 128 px
    the full image cost 1.9 s of a 2.1 s localization. The demo's windows wrap at the image's edges (as np.roll)."""
    a, b = _windows(now, h, w), _windows(demo, h, w)
    best = np.full(a.shape[:2], -1.0)
    rows, cols = (np.arange(n) for n in b.shape[:2])
    if inside is not None:
        if not inside.any():
            return best
        rows, cols = rows[inside.any(1)], cols[inside.any(0)]
        rows, cols = np.arange(rows[0], rows[-1] + 1), np.arange(cols[0], cols[-1] + 1)
    box = np.ix_(rows, cols)
    a = a[box]
    for di in range(-reach, reach + 1):
        for dj in range(-reach, reach + 1):
            shifted = b[np.ix_((rows - di) % b.shape[0], (cols - dj) % b.shape[1])]  # np.roll(b, (di, dj))[box]
            best[box] = np.maximum(best[box], (a * shifted).sum(-1))
    return best


def _subpixel(score: np.ndarray, i: int, j: int) -> tuple[float, float]:
    """The peak at (i, j) refined by a parabola through its neighbours along each axis."""
    def refine(a: float, b: float, c: float) -> float:
        d = a - 2 * b + c
        if not np.isfinite(d) or d >= 0:  # a neighbour outside the search: no parabola
            return 0.0
        return float(np.clip(0.5 * (a - c) / d, -0.5, 0.5))

    di = refine(score[i - 1, j], score[i, j], score[i + 1, j]) if 0 < i < score.shape[0] - 1 else 0.0
    dj = refine(score[i, j - 1], score[i, j], score[i, j + 1]) if 0 < j < score.shape[1] - 1 else 0.0
    return i + di, j + dj


@dataclass(frozen=True)
class Match:
    """Where the demo's patch was found, and how sure that is:
    score: the normalized cross-correlation of the demo's patch with the image there (1: the same pixels up to
      brightness and contrast; an object that left the scene leaves only chance likeness);
    margin: how far that match (after the search's distance and still-standing penalties) stands above the best one
      elsewhere, at least a patch away (0: a look-alike or nothing in particular competes);
    moved_m: how far the estimate lies from the demo's position, on the table."""

    point: np.ndarray
    score: float
    margin: float
    moved_m: float

    def to_dict(self) -> dict[str, float]:
        return {"score": round(self.score, 4), "margin": round(self.margin, 4), "moved_m": round(self.moved_m, 4)}


def find(demo_image: np.ndarray, image: np.ndarray, camera: Camera, point: np.ndarray, radius_m: float,
         demo_end: np.ndarray | None = None) -> np.ndarray:
    """Where the thing at `point` (robot frame) in demo_image is in image: the robot-frame point [3] on the
    horizontal plane through `point` (the demo's position itself if the patch leaves the image)."""
    return match(demo_image, image, camera, point, radius_m, demo_end).point


def _taken_from(first: np.ndarray, end: np.ndarray, cu: int, cv: int, r: int, reach: int) -> tuple[int, int]:
    """The whole pixel within `reach` of (cu, cv) whose (2r + 1)-window changed most between the demo's first and
    last frames: where the thing the hand took away stood, whatever the calibration says."""
    from numpy.lib.stride_tricks import sliding_window_view

    diff = np.abs(first - end).sum(-1)  # [H, W]
    changed = (sliding_window_view(diff, (2 * r + 1, 2 * r + 1)) * _weights(2 * r + 1, 2 * r + 1)).sum((-2, -1))
    ii, jj = np.mgrid[:changed.shape[0], :changed.shape[1]]  # window (i, j) is centred at pixel (i + r, j + r)
    near = (ii + r - cv) ** 2 + (jj + r - cu) ** 2 <= reach * reach
    i, j = np.unravel_index(int(np.argmax(np.where(near, changed, -np.inf))), changed.shape)
    # where the calibration puts it changed nearly as much: it stood there (a bowl's rim changes more than its middle)
    if changed[cv - r, cu - r] >= REFINE_KEEP * changed[i, j]:
        return cu, cv
    return int(j) + r, int(i) + r


def match(demo_image: np.ndarray, image: np.ndarray, camera: Camera, point: np.ndarray, radius_m: float,
          demo_end: np.ndarray | None = None) -> Match:
    """`find`'s answer with its confidence (a patch outside the image: the demo's position, score and margin 0).
    With the demo's last frame `demo_end` (and REFINE_RADIUS_M > 0) the patch is cut where the thing stood in the
    demo's first frame by what the demo took away, not only by where the calibration projects `point`."""
    demo, now = np.asarray(demo_image, np.float64), np.asarray(image, np.float64)
    ppm = camera.pixels_per_m(point)
    r = max(2, int(round(radius_m * ppm)))
    u, v = camera.project(point)
    # the patch around the nearest whole pixel: on the held-out tasks' first frames this finds more objects than
    # cutting it at the pixel the point falls in (floor), e.g. the bowl next to the plate moved 5 cm: 7 of 10
    # within 2 cm against 0 of 10 (the patch is 7 px wide at 64 px: one column decides what it shows)
    cu, cv = int(round(u)), int(round(v))
    H, W = demo.shape[:2]
    if not (r <= cv < H - r and r <= cu < W - r):
        return Match(np.asarray(point, np.float64).copy(), 0.0, 0.0, 0.0)
    point = origin = np.asarray(point, np.float64)
    if demo_end is not None and REFINE_RADIUS_M > 0:
        ru, rv = _taken_from(demo, np.asarray(demo_end, np.float64), cu, cv, r, int(round(REFINE_RADIUS_M * ppm)))
        if (ru, rv) != (cu, cv) and r <= rv < H - r and r <= ru < W - r:
            # where it stood, through the declared calibration: the displacement is measured from there, so a
            # consistent calibration error cancels
            u, v, cu, cv = u + ru - cu, v + rv - cv, ru, rv
            origin = camera.on_plane(np.array([u, v]), float(point[2]))
    template = demo[cv - r:cv + r + 1, cu - r:cu + r + 1]
    ncc = score = _ncc_map(template, now)  # score[i, j]: the patch centred at (v, u) = (i + r, j + r)
    ii, jj = np.mgrid[:score.shape[0], :score.shape[1]]
    # each window's estimate on the table, and how far it is from the demo's position there: in metres on the
    # plane, not pixels over the point's scale, which near the horizon let a match 0.9 m away pass for one 0.3 m away
    seen = camera.on_plane(np.stack([u + jj + r - cu, v + ii + r - cv], -1), float(point[2]))
    dist_m = np.linalg.norm(seen[..., :2] - origin[:2], axis=-1)
    # a look-alike that stood still since the demo (the second bowl) is not the one that moved; where the demo's
    # own object stood (within STILL_M) standing still is the answer
    alike = _static(demo, now, 2 * r + 1, 2 * r + 1, max(1, int(round(STILL_M * ppm))), dist_m <= SEARCH_RADIUS_M)
    still = STATIC_WEIGHT * np.clip(alike - STATIC_NCC, 0.0, None) * (dist_m > STILL_M)
    score = np.where(dist_m <= SEARCH_RADIUS_M, score - NEAR_WEIGHT * dist_m - still, -np.inf)
    i, j = np.unravel_index(int(np.argmax(score)), score.shape)
    fi, fj = _subpixel(score, int(i), int(j))
    # the second peak: the best window at least a patch (2r + 1 px) from the first
    apart = np.maximum(np.abs(ii - i), np.abs(jj - j)) > 2 * r
    rest = score[apart & np.isfinite(score)]
    margin = float(score[i, j] - rest.max()) if rest.size else 0.0
    # the patch's shift applied to the point's own projection: the estimate keeps the projection's sub-pixel part
    # (cutting the patch at whole pixels once moved every estimate up to half a pixel, ~1 cm on the table)
    found = camera.on_plane(np.array([u + fj + r - cu, v + fi + r - cv]), float(point[2]))
    if origin is not point:  # refined: the thing's move, from where it stood, applied to the demo's point
        found = found - origin + point
    return Match(found, float(ncc[i, j]), margin, float(np.linalg.norm(found[:2] - np.asarray(point)[:2])))


def _bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """image [H, W, C] sampled at pixel coordinates uv [..., 2] (u right, v down; pixel i spans [i, i + 1)),
    bilinear, edges clamped -> [..., C]."""
    H, W = image.shape[:2]
    x = np.clip(uv[..., 0] - 0.5, 0, W - 1)
    y = np.clip(uv[..., 1] - 0.5, 0, H - 1)
    x0, y0 = np.minimum(x.astype(int), W - 2), np.minimum(y.astype(int), H - 2)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    top = image[y0, x0] * (1 - fx) + image[y0, x0 + 1] * fx
    bottom = image[y0 + 1, x0] * (1 - fx) + image[y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bottom * fy


# The object's turn about the vertical since the demo: the demo's patch around the grasp point (YAW_RADIUS_M: the
# object's extent, not only the grasp's neighbourhood, so a turn moves its edges by pixels) compared with the
# current image sampled on that patch's table points turned by each angle about the found point, YAW_STEP_RAD apart
# within YAW_RANGE_RAD, the best refined by a parabola. A turn beyond the range reads as the range's edge.
YAW_RADIUS_M = 0.08
YAW_RANGE_RAD = 0.4
YAW_STEP_RAD = 0.02
YAW_JITTER_PX = 6  # pixels either way around the found point


def turn(demo_image: np.ndarray, image: np.ndarray, camera: Camera, point: np.ndarray, found: np.ndarray,
         radius_m: float = YAW_RADIUS_M) -> tuple[float, np.ndarray]:
    """(how far the thing at `point` in demo_image turned, radians counter-clockwise seen from above (about +z);
    where it stands now [3]), given that `match` found it at `found` in image (robot-frame points on the table
    plane through `point`). The larger turned patch also places it along its length, where a long uniform object
    (a pen) matched by the grasp's patch alone slides toward the demo's position. (0.0, found) where the patch
    leaves the demo's image."""
    demo, now = np.asarray(demo_image, np.float64), np.asarray(image, np.float64)
    point, found = np.asarray(point, np.float64), np.asarray(found, np.float64)
    r = max(2, int(round(radius_m * camera.pixels_per_m(point))))
    cu, cv = (int(round(x)) for x in camera.project(point))
    H, W = demo.shape[:2]
    if not (r <= cv < H - r and r <= cu < W - r):
        return 0.0, found.copy()
    template = demo[cv - r:cv + r + 1, cu - r:cu + r + 1]
    v, u = np.mgrid[cv - r:cv + r + 1, cu - r:cu + r + 1] + 0.5  # the patch's pixel centres
    rel = camera.on_plane(np.stack([u, v], -1), float(point[2]))[..., :2] - point[:2]  # [2r+1, 2r+1, 2] table offsets
    wt = _weights(2 * r + 1, 2 * r + 1)[..., None]
    t = (template - (template * wt).sum((0, 1))) * np.sqrt(wt)
    angles = np.arange(-YAW_RANGE_RAD, YAW_RANGE_RAD + 1e-9, YAW_STEP_RAD)
    # the turned patch may fit best a little beside the found point (a thin object's estimate slides along it)
    step = 1.0 / camera.pixels_per_m(point)
    jitter = np.stack(np.meshgrid(*[np.arange(-YAW_JITTER_PX, YAW_JITTER_PX + 1) * step] * 2), -1).reshape(-1, 2)
    scores, best = np.empty(len(angles)), np.zeros(len(angles), int)
    for k, a in enumerate(angles):
        c, s = np.cos(a), np.sin(a)
        turned = found[:2] + rel @ np.array([[c, s], [-s, c]])  # each offset turned by a about the found point
        pts = turned[None] + jitter[:, None, None]  # [J, 2r+1, 2r+1, 2]
        pts = np.concatenate([pts, np.full(pts.shape[:-1] + (1,), float(point[2]))], -1)
        w = _bilinear(now, camera.project(pts))
        w = (w - (w * wt).sum((1, 2), keepdims=True)) * np.sqrt(wt)
        ncc = (w * t).sum((1, 2, 3)) / (np.sqrt((w ** 2).sum((1, 2, 3)) * (t ** 2).sum()) + 1e-9)
        best[k] = int(np.argmax(ncc))
        scores[k] = ncc[best[k]]
    k = int(np.argmax(scores))
    at = found.copy()
    at[:2] += jitter[best[k]]
    if 0 < k < len(angles) - 1:
        a, b, c = scores[k - 1], scores[k], scores[k + 1]
        d = a - 2 * b + c
        if d < 0:
            return float(angles[k] + YAW_STEP_RAD * np.clip(0.5 * (a - c) / d, -0.5, 0.5)), at
    return float(angles[k]), at


STATUSES = ("found", "uncertain", "not_found")


@dataclass(frozen=True)
class Trust:
    """When an estimate is trusted (sampling.json's localize_* settings): a match whose score is below min_score
    shows nothing of the demo's object (`not_found`); one at least sure_score, with a margin of at least sure_margin
    over the next best place and at most sure_within_m from the demo's position, is `found`; anything between is
    `uncertain` (a look-alike far away is the usual case: LIBERO's second black bowl, 19-21 cm off)."""

    min_score: float
    sure_score: float
    sure_margin: float
    sure_within_m: float
    min_destination_score: float | None = None  # the destination's floor (None: min_score)

    def status(self, m: Match, destination: bool = False) -> str:
        floor = self.min_destination_score if destination and self.min_destination_score is not None else \
            self.min_score
        if m.score < floor:
            return "not_found"
        sure = m.score >= self.sure_score and m.margin >= self.sure_margin and m.moved_m <= self.sure_within_m
        return "found" if sure else "uncertain"


@dataclass(frozen=True)
class Localization:
    """How far the demo's object and destination moved (d_obj, d_dest [3], metres, horizontal), with each match, and
    how far the object turned about the vertical (yaw, radians; 0 unless asked for: `turn`)."""

    d_obj: np.ndarray
    d_dest: np.ndarray
    object: Match
    destination: Match
    yaw: float = 0.0

    def status(self, trust: Trust) -> str:
        """The less sure of the two estimates' statuses: the path moves with both."""
        return max((trust.status(self.object), trust.status(self.destination, destination=True)), key=STATUSES.index)

    def confidence(self) -> dict[str, dict[str, float]]:
        return {"object": self.object.to_dict(), "destination": self.destination.to_dict()}


def localization(demo_image: np.ndarray, image: np.ndarray, camera: Camera, grasp: np.ndarray,
                 release: np.ndarray, demo_end: np.ndarray | None = None, turned: bool = False) -> Localization:
    """How far the demo's object and destination moved between the demo's first frame and `image` (the current
    frame of the same camera), horizontally, and how sure each estimate is. `demo_end`: the demo's last frame, where
    the object is gone from its place (`match`). `turned`: also how far the object turned (`turn`)."""
    obj = match(demo_image, image, camera, grasp, OBJECT_RADIUS_M, demo_end)
    foot = np.array([release[0], release[1], grasp[2]])  # the destination under the release, at the object's height
    dest = match(demo_image, image, camera, foot, DESTINATION_RADIUS_M, demo_end if REFINE_DESTINATION else None)
    d_obj, d_dest = obj.point - grasp, dest.point - foot
    yaw = 0.0
    if turned:
        yaw, at = turn(demo_image, image, camera, grasp, obj.point)
        d_obj = at - grasp
    d_obj[2] = d_dest[2] = 0.0
    return Localization(d_obj, d_dest, obj, dest, yaw)


def displacement(demo_image: np.ndarray, image: np.ndarray, camera: Camera, grasp: np.ndarray,
                 release: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(d_obj, d_dest) [3] each, metres: `localization`'s displacements alone."""
    found = localization(demo_image, image, camera, grasp, release)
    return found.d_obj, found.d_dest


@dataclass(frozen=True)
class DemoView:
    """What localizing needs from one demo, kept beside its encoding: its first calibrated camera, that camera's
    first frame (the scene before the hand touched anything) and where the demo's hand closed and opened."""

    camera: str
    calibration: Camera
    first_frame: np.ndarray
    grasp: np.ndarray
    release: np.ndarray
    last_frame: np.ndarray | None = None

    @classmethod
    def of(cls, demo: dict, cameras: tuple[str, ...] | list[str],
           layout: Layout) -> "DemoView | None":
        """From a demo dict (images, state, actions in robot units, calibration {camera: [3, 4]} for its images) of
        a robot of `layout`; None when no camera is calibrated or the demo never closes the gripper."""
        calibrated = [c for c in cameras if c in (demo.get("calibration") or {})]
        points = demo_points(demo["state"], demo["actions"], layout)
        if not calibrated or points is None:
            return None
        cam = calibrated[0]
        frames = demo["images"][cam]
        first = np.asarray(frames[0])
        return cls(cam, Camera(np.asarray(demo["calibration"][cam], np.float64), first.shape[:2]), first, *points,
                   last_frame=np.asarray(frames[-1]))

    def localize(self, images: dict[str, np.ndarray], turned: bool = False) -> Localization:
        """How far the demo's object and destination moved, seen in `images` (an observation's, the same camera at
        the same size as the demo's frames), and how sure that is; `turned`: also how far the object turned."""
        return localization(self.first_frame, images[self.camera], self.calibration, self.grasp, self.release,
                            self.last_frame, turned)

    def locate(self, images: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """(d_obj, d_dest) [3] each, metres: `localize`'s displacements alone."""
        found = self.localize(images)
        return found.d_obj, found.d_dest
