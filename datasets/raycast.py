"""Ray casting of marker spheres in one view: which rays reach which marker, and how bright.

For each marker a box of pixels around its silhouette is cast with n x n rays a
pixel. Each ray stands for a 1/n x 1/n px cell, and the share of the cell inside
the silhouette (an exact conic in ideal pixels) weights it, so the rim is
integrated exactly to first order rather than aliased. Rays are then tested
against the other markers and the occluders, and against each marker's tape.
See :mod:`datasets.render` for the image it feeds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calib.camera import Camera, _distortion_jacobian
from datasets.geometry import SceneFrame, segment_distances, sphere_hit_distance
from datasets.silhouette import silhouette_boundary, silhouette_ellipse

__all__ = ["CastResult", "box_pixels", "cast_markers", "marker_boxes"]


def marker_boxes(camera: Camera, centers_cam: np.ndarray, radius: np.ndarray, pad: int):
    """Pixel bounding boxes (x0, y0, x1, y1 inclusive) of visible silhouettes, and which."""
    w, h = camera.size
    dist = np.linalg.norm(centers_cam, axis=1)
    with np.errstate(invalid="ignore"):
        sin_b = radius / dist
        u_z = centers_cam[:, 2] / dist
        # The whole cone in front of the camera plane (with margin), finite rows only.
        ok = np.isfinite(dist) & (dist > radius * 1.001) & (u_z > sin_b + 0.02)
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        return idx, np.zeros((0, 4), dtype=np.int64)
    bnd = silhouette_boundary(centers_cam[idx], radius[idx], n_points=24)
    m = len(idx)
    px = camera.normalized_to_pixels(bnd.reshape(-1, 2)).reshape(m, -1, 2)
    # Distortion far outside the field of view can fold; drop markers far off-image.
    lo = np.nanmin(px, axis=1)
    hi = np.nanmax(px, axis=1)
    x0 = np.floor(lo[:, 0]).astype(np.int64) - pad
    y0 = np.floor(lo[:, 1]).astype(np.int64) - pad
    x1 = np.ceil(hi[:, 0]).astype(np.int64) + pad
    y1 = np.ceil(hi[:, 1]).astype(np.int64) + pad
    inside = (x1 >= 0) & (y1 >= 0) & (x0 <= w - 1) & (y0 <= h - 1)
    big = (hi - lo).max(axis=1) < max(w, h)  # guard against folded distortion
    keep = inside & big & np.all(np.isfinite(px), axis=(1, 2))
    box = np.stack([x0, y0, x1, y1], axis=1)[keep]
    return idx[keep], box


def _subpixel_normalized(camera: Camera, px: np.ndarray, py: np.ndarray, n: int,
                         centres: np.ndarray | None = None):
    """Undistorted normalised coordinates of the n x n sub-samples of each pixel.

    Each pixel centre is undistorted exactly (Newton); the sub-pixel offsets
    are mapped through the inverse Jacobian of the distortion at that centre.

    Returns
    -------
    xs : (P, n*n, 2) float
        Undistorted normalised coordinates.
    jac : (4, P) float
        ``(J00, J01, J10, J11)`` of the map from distorted to ideal pixels at
        each pixel centre (the identity without distortion).

    ``centres``, if given, are the pixel centres already undistorted, (P, 2).
    """
    K = camera.K
    fx, fy = K[0, 0], K[1, 1]
    o = (np.arange(n) + 0.5) / n - 0.5
    ox, oy = np.meshgrid(o, o)
    dxd = ox.ravel() / fx  # offsets in distorted normalised units
    dyd = oy.ravel() / fy
    if centres is None:
        centres = camera.pixels_to_normalized(np.stack([px, py], axis=1).astype(np.float64))
    if not np.any(camera.dist):
        one, zero = np.ones(len(px)), np.zeros(len(px))
        xs = centres[:, None, :] + np.stack([dxd, dyd], axis=-1)[None, :, :]
        return xs, np.stack([one, zero, zero, one])
    a, b, c, d = _distortion_jacobian(centres[:, 0], centres[:, 1], camera.dist)
    det = a * d - b * c
    # Inverse Jacobian applied to the distorted offsets.
    ux = (d[:, None] * dxd[None, :] - b[:, None] * dyd[None, :]) / det[:, None]
    uy = (-c[:, None] * dxd[None, :] + a[:, None] * dyd[None, :]) / det[:, None]
    xs = np.stack([centres[:, 0:1] + ux, centres[:, 1:2] + uy], axis=-1)
    return xs, np.stack([d / det, -b / det * fx / fy, -c / det * fy / fx, a / det])


def _cell_coverage(dist: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Fraction of a ray's sub-cell inside an edge at signed distance ``dist`` (px, + inside).

    The cell is a parallelogram whose extents along the edge normal are ``a``
    and ``b`` (px); the covered fraction is the distribution function of the
    sum of two uniform variables of those widths (a trapezoid), exact for a
    straight edge.
    """
    A = np.maximum(a, b)
    B = np.maximum(np.minimum(a, b), 1e-12)
    lo, mid = (A + B) / 2, (A - B) / 2
    s = np.clip(dist, -lo, lo)
    ramp_lo = (s + lo) ** 2 / (2 * A * B)
    ramp_hi = 1 - (lo - s) ** 2 / (2 * A * B)
    linear = (s + A / 2) / A
    return np.where(s <= -mid, ramp_lo, np.where(s >= mid, ramp_hi, linear))


@dataclass(frozen=True, eq=False)
class CastResult:
    """Result of ray casting the boxes of ``m`` markers.

    Areas are in pixels (coverage-weighted rays divided by the rays a pixel).
    """

    mi: np.ndarray         # (P,) int: marker (row in the rendered subset) of each box pixel
    starts: np.ndarray     # (m + 1,) int: ranges of each marker's box pixels
    light: np.ndarray      # (P,) float: lit area x shading of each box pixel, in [0, 1]
    cells: np.ndarray      # (P, n*n) float: the same for each pixel's n x n cells (row-major)
    n_hit: np.ndarray      # (m,) silhouette area inside the image, px
    n_lit: np.ndarray      # (m,) of that, lit (visible, untaped)
    n_tape: np.ndarray     # (m,) of that, on tape
    n_block: np.ndarray    # (m,) of that, behind another marker or an occluder
    lit_xy: np.ndarray     # (m, 2) px: light-weighted centroid of the lit rays (NaN if none)


@dataclass(frozen=True, eq=False)
class _Traced:
    """Per-pixel sums over a pixel's rays, each divided by the rays a pixel."""

    cells: np.ndarray  # (P, n*n) lit coverage x shading of each 1/n x 1/n cell, row-major
    light: np.ndarray  # (P,) lit coverage x shading (the mean of the cells)
    mx: np.ndarray     # (P,) its first moment in x, px
    my: np.ndarray     # (P,) in y
    hit: np.ndarray    # (P,) coverage of the silhouette
    lit: np.ndarray    # (P,) coverage lit
    tape: np.ndarray   # (P,) coverage on tape
    block: np.ndarray  # (P,) coverage hidden
    edge: np.ndarray   # (P,) bool: a tape, occluder or marker edge crosses the pixel


def cast_markers(camera: Camera, frame: SceneFrame, idx: np.ndarray, Cc: np.ndarray,
                 R: np.ndarray, box: np.ndarray, n: int, limb_exponent: float,
                 refine: int = 4) -> CastResult:
    """Cast the boxes of ``m`` markers and sum, per pixel, the light of their rays.

    Parameters
    ----------
    camera : Camera
    frame : SceneFrame
    idx : (m,) int
        Rows of ``frame`` being rendered.
    Cc : (m, 3) float
        Their centres in the camera frame, metres.
    R : (m,) float
        Their radii, metres.
    box : (m, 4) int
        Pixel boxes ``(x0, y0, x1, y1)``, inclusive, inside the image.
    n : int
        Rays per pixel along each axis.
    limb_exponent : float
        Brightness ``cos(theta) ** limb_exponent``.
    refine : int
        Pixels crossed by the edge of tape, an occluder or another marker
        (some of their rays lit, some hidden) are cast again with
        ``refine * n`` rays along each axis; 1 turns this off. (The
        silhouette's own rim needs no refinement: its coverage is exact.)

    Returns
    -------
    CastResult
    """
    m = len(idx)
    mi_box, px, py, box_starts = box_pixels(box)
    # Drop the pixels that lie wholly outside their silhouette: the first-order
    # distance to the rim never overstates the distance outside, and a pixel's
    # cells reach at most ~0.75 px from its centre.
    centres = camera.pixels_to_normalized(np.stack([px, py], axis=1).astype(np.float64))
    conic = silhouette_ellipse(camera.K, Cc, R).conic
    keep = np.flatnonzero(_rim_distance(camera, centres, conic[mi_box]) > -1.0)
    mi, px, py, centres = mi_box[keep], px[keep], py[keep], centres[keep]
    args = (camera, frame, idx, Cc, R, conic, box, limb_exponent)
    tr = _trace(*args, mi, px, py, centres, n)
    if refine > 1 and tr.edge.any():
        # An edge can also pass between the rays of a neighbouring pixel: refine those too.
        e = np.flatnonzero(_dilate(tr.edge, keep, mi, px, py, box, box_starts))
        fine = _trace(*args, mi[e], px[e], py[e], centres[e], n * refine)
        for name in ("light", "mx", "my", "hit", "lit", "tape", "block"):
            getattr(tr, name)[e] = getattr(fine, name)
        # The fine cells, averaged back onto the pixel's n x n cells.
        tr.cells[e] = fine.cells.reshape(len(e), n, refine, n, refine).mean(axis=(2, 4)).reshape(
            len(e), n * n)

    def per_marker(v):
        return np.bincount(mi, weights=v, minlength=m)

    w_tot = per_marker(tr.light)
    with np.errstate(invalid="ignore", divide="ignore"):
        lit_xy = np.stack([per_marker(tr.mx) / w_tot, per_marker(tr.my) / w_tot], axis=1)
    light = np.zeros(len(mi_box))
    light[keep] = tr.light
    cells = np.zeros((len(mi_box), n * n))
    cells[keep] = tr.cells
    return CastResult(mi=mi_box, starts=box_starts, light=light, cells=cells,
                      n_hit=per_marker(tr.hit),
                      n_lit=per_marker(tr.lit), n_tape=per_marker(tr.tape),
                      n_block=per_marker(tr.block), lit_xy=lit_xy)


def _dilate(flag: np.ndarray, keep: np.ndarray, mi: np.ndarray, px: np.ndarray, py: np.ndarray,
            box: np.ndarray, box_starts: np.ndarray) -> np.ndarray:
    """Flags of the kept pixels grown by one pixel (8-neighbourhood) within each marker's box."""
    grid = np.zeros(box_starts[-1], dtype=bool)
    grid[keep[flag]] = True
    x0, y0 = box[mi, 0], box[mi, 1]
    bw = box[mi, 2] - x0 + 1
    bh = box[mi, 3] - y0 + 1
    out = flag.copy()
    for ddx in (-1, 0, 1):
        for ddy in (-1, 0, 1):
            if ddx == 0 and ddy == 0:
                continue
            qx, qy = px - x0 + ddx, py - y0 + ddy
            ok = (qx >= 0) & (qx < bw) & (qy >= 0) & (qy < bh)
            j = box_starts[mi[ok]] + qy[ok] * bw[ok] + qx[ok]
            out[np.flatnonzero(ok)[grid[j]]] = True
    return out


def _trace(camera: Camera, frame: SceneFrame, idx: np.ndarray, Cc: np.ndarray, R: np.ndarray,
           conic: np.ndarray, box: np.ndarray, limb_exponent: float, mi: np.ndarray,
           px: np.ndarray, py: np.ndarray, centres: np.ndarray, n: int) -> _Traced:
    """Trace n x n rays through each listed pixel (``mi`` sorted by marker)."""
    m = len(idx)
    starts = np.searchsorted(mi, np.arange(m + 1))
    xs, jac = _subpixel_normalized(camera, px, py, n, centres)  # (P, S, 2)
    inv = 1.0 / np.sqrt(xs[..., 0] ** 2 + xs[..., 1] ** 2 + 1.0)
    dx, dy, dz = xs[..., 0] * inv, xs[..., 1] * inv, inv  # unit rays, camera frame, (P, S)
    cx, cy, cz = (Cc[mi, k][:, None] for k in range(3))
    b = dx * cx + dy * cy + dz * cz
    disc = b * b - (cx * cx + cy * cy + cz * cz - (R[mi] ** 2)[:, None])
    # Each ray stands for a 1/n x 1/n px cell: the share of that cell inside the
    # silhouette (an exact conic in ideal pixels) replaces a 0/1 hit at the rim.
    cover = _silhouette_coverage(camera, xs, jac, conic[mi], n)
    hit = cover > 0
    t = np.where(hit, b - np.sqrt(np.maximum(disc, 0.0)), np.inf)
    blocked = np.zeros_like(hit)

    # Other markers in front: pairs of overlapping boxes (a loop over pairs, not pixels).
    if m > 1:
        ov = ((box[:, None, 0] <= box[None, :, 2]) & (box[None, :, 0] <= box[:, None, 2])
              & (box[:, None, 1] <= box[None, :, 3]) & (box[None, :, 1] <= box[:, None, 3]))
        np.fill_diagonal(ov, False)
        for i, j in zip(*np.nonzero(ov)):
            sl = slice(starts[i], starts[i + 1])
            if sl.start == sl.stop:
                continue
            dd = np.stack([dx[sl].ravel(), dy[sl].ravel(), dz[sl].ravel()], axis=1)
            tj = sphere_hit_distance(np.zeros(3), dd, Cc[j], R[j]).reshape(t[sl].shape)
            blocked[sl] |= tj < t[sl]
    # Occluders: only the rays that reach a marker whose sight line passes within
    # reach of the occluder's bounding capsule (the marker's rays stay within R of it).
    if frame.occluders and m:
        cam_c = camera.center
        centres_w = frame.positions[idx]
        caps = [occ.bounding_capsule() for occ in frame.occluders]
        near = segment_distances(np.broadcast_to(cam_c, centres_w.shape), centres_w,
                                 np.array([c[0] for c in caps]), np.array([c[1] for c in caps]))
        reach = np.array([c[2] for c in caps])[None, :] + 1.01 * R[:, None] + 1e-9
        for k, occ in enumerate(frame.occluders):
            cand = np.flatnonzero(near[:, k] <= reach[:, k])
            if len(cand) == 0:
                continue
            rows = _rows_of(cand, starts)
            pr, ps = np.nonzero(hit[rows])
            if len(pr) == 0:
                continue
            rr = rows[pr]
            dd = np.stack([dx[rr, ps], dy[rr, ps], dz[rr, ps]], axis=1)
            to = occ.hit_distance(cam_c, dd @ camera.R)
            blocked[rr, ps] |= to < t[rr, ps]

    tt = np.where(hit, t, 0.0)
    nx, ny, nz = dx * tt - cx, dy * tt - cy, dz * tt - cz
    # Unit normals; for rim cells whose ray just misses, at the ray's closest point.
    rinv = 1.0 / np.maximum(np.sqrt(nx * nx + ny * ny + nz * nz), 1e-300)
    nx, ny, nz = nx * rinv, ny * rinv, nz * rinv
    axis_c = frame.tape_axis[idx] @ camera.R.T  # tape axes in the camera frame
    has_tape = np.any(axis_c != 0, axis=1)
    taped = np.zeros_like(hit)
    if np.any(has_tape):
        ax, ay, az = (axis_c[mi, k][:, None] for k in range(3))
        taped = hit & has_tape[mi][:, None] & (
            nx * ax + ny * ay + nz * az > frame.tape_cos[idx][mi][:, None])
    lit = hit & ~blocked & ~taped
    if limb_exponent:
        cos_theta = np.clip(-(nx * dx + ny * dy + nz * dz), 0.0, 1.0)
        shade = np.where(lit, cover * cos_theta**limb_exponent, 0.0)
    else:
        shade = np.where(lit, cover, 0.0)
    S = n * n

    def area(mask):
        return np.where(mask, cover, 0.0).sum(axis=1) / S

    hidden = hit & ~lit
    o = (np.arange(n) + 0.5) / n - 0.5
    ox, oy = (g.ravel() for g in np.meshgrid(o, o))
    light = shade.sum(axis=1) / S
    return _Traced(cells=shade, light=light, mx=px * light + shade @ ox / S, my=py * light + shade @ oy / S,
                   hit=area(hit), lit=area(lit), tape=area(hit & taped),
                   block=area(hit & blocked & ~taped),
                   edge=np.any(lit, axis=1) & np.any(hidden, axis=1))


def box_pixels(box: np.ndarray):
    """Flat pixel coordinates of a list of inclusive boxes, row-major within each box.

    Returns ``(marker index, x, y, starts)``: (P,), (P,), (P,) int and (m + 1,) int.
    """
    bw = box[:, 2] - box[:, 0] + 1
    bh = box[:, 3] - box[:, 1] + 1
    npix = bw * bh
    starts = np.concatenate([[0], np.cumsum(npix)])
    mi = np.repeat(np.arange(len(box)), npix)
    local = np.arange(starts[-1]) - starts[mi]
    return mi, box[mi, 0] + local % bw[mi], box[mi, 1] + local // bw[mi], starts


def _rows_of(markers: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Pixel rows (indices into the cast arrays) of the given markers, concatenated."""
    lengths = starts[markers + 1] - starts[markers]
    first = np.repeat(starts[markers] - np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths)
    return first + np.arange(lengths.sum())


def _rim_distance(camera: Camera, xy: np.ndarray, Q: np.ndarray, grad: bool = False):
    """First-order signed distance (ideal px, + inside) of points to silhouette conics.

    Parameters
    ----------
    xy : (P, ...) float, undistorted normalised coordinates (last axis 2).
    Q : (P, 3, 3) float, each point's conic in ideal pixels (negative inside).
    grad : bool
        Also return the unit outward normal ``(ex, ey)``.
    """
    K = camera.K
    u = K[0, 0] * xy[..., 0] + K[0, 2]
    v = K[1, 1] * xy[..., 1] + K[1, 2]
    shape = (len(Q),) + (1,) * (u.ndim - 1)
    q00, q01, q02 = (Q[:, 0, k].reshape(shape) for k in range(3))
    q11, q12, q22 = Q[:, 1, 1].reshape(shape), Q[:, 1, 2].reshape(shape), Q[:, 2, 2].reshape(shape)
    gx = 2 * (q00 * u + q01 * v + q02)
    gy = 2 * (q01 * u + q11 * v + q12)
    q = u * (q00 * u + 2 * q01 * v + 2 * q02) + v * (q11 * v + 2 * q12) + q22
    gn = np.maximum(np.hypot(gx, gy), 1e-300)
    if grad:
        return -q / gn, gx / gn, gy / gn
    return -q / gn


def _silhouette_coverage(camera: Camera, xs: np.ndarray, jac: np.ndarray, Q: np.ndarray,
                         n: int) -> np.ndarray:
    """Share of each ray's sub-cell inside its marker's silhouette, (P, S) float in [0, 1]."""
    dist, ex, ey = _rim_distance(camera, xs, Q, grad=True)
    j00, j01, j10, j11 = (j[:, None] for j in jac)
    h = 1.0 / n
    # Cell extents along the normal: the cell is J times a square of side h.
    a = h * np.abs(j00 * ex + j10 * ey)
    b = h * np.abs(j01 * ex + j11 * ey)
    return _cell_coverage(dist, a, b)
