"""Split the selected points into connected regions and rank them by score mass.

Connectivity: two selected points are linked when they fall in the same or a neighbouring (26-connected)
cell of a grid of size `radius`; components of that cell graph are the regions. Working on occupied cells
(not point pairs) keeps it O(M log M) in the number of selected points M; only selected points are touched.
With a `split_radius`, each component is parted into the components of that finer grid when the parting
is into instances, not into speckle: at least two pieces, each holding SPLIT_SHARE of the component, together
SPLIT_COVER of it (the hob's four zones, a cupboard's doors; a selection of every other point breaks into
many small pieces and stays whole). Pieces of a parted component that are below the share stay pieces.
Score mass of a region = sum over its points of (score - threshold) + a small floor, so larger and more
confident regions rank first. Regions smaller than `min_points` are dropped (unless that drops all).

Parts inside a region (`best_part`): a region often holds two parts of one object whose scores differ by less
than the histogram threshold can resolve (a drawer's handle and its front, a cabinet's handles on its doors).
Given the part each point's feature decodes to (the engine names it from the field's vocabulary), the region
keeps the decoded part with the highest mean score among those of PART_MIN_POINTS points or more; the other
points leave the selection.

Weak regions (`strong_regions`): the threshold sits at one valley of the whole cloud's histogram, so a large
surface scoring just above it (a door panel, a wall) can join the part the instruction names (the door's
handle, the light switch beside it) and outweigh it in score mass. A region whose mean score excess over the
threshold is below a share of the best mean excess (among regions of PART_MIN_POINTS points or more) is weak:
by that mean the handle stands out, where by mass the panel does. The engine drops a weak region unless it is
the same part as a strong one (another instance of the answer, scored lower in another room).

Further instances (`apart`, `cell_majority`): points below the threshold can be other instances of the
answer's part (the hob's other burners, scored a little lower than the first). Of the points scoring above a
lower threshold (query/threshold.py sibling_threshold), `apart` keeps those not joined to the selection
through the region grid (a further instance is a part of its own, never the rim of a region already in the
answer); the engine keeps those of them decoding to the answer's part where they are most of their grid
cell's points (`cell_majority`: a point decoding to the part amid a door panel's points is noise, not a part).
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .. import native
from .result import Region

_OFFSETS = np.array([(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)
                     if (dx, dy, dz) > (0, 0, 0)], np.int64)  # 13 half-neighbourhood offsets
_SHIFT = 21
_DELTAS = (_OFFSETS[:, 0] << (2 * _SHIFT)) + (_OFFSETS[:, 1] << _SHIFT) + _OFFSETS[:, 2]  # packed offsets
SPLIT_SHARE = 0.1   # a piece that parts a component holds at least this share of its points
SPLIT_COVER = 0.8   # ... and such pieces together hold at least this share
_BIAS = 1 << (_SHIFT - 1)
PART_MIN_POINTS = 20  # a decoded part inside a region competes when it has this many points (as min_peak_points)


def _grid(xyz: np.ndarray, radius: float) -> np.ndarray:
    """(M, 3) int64 cell of each point in the grid of cell size `radius`."""
    return np.floor(np.asarray(xyz, np.float64) / max(radius, 1e-9)).astype(np.int64)


def _pack(g: np.ndarray) -> np.ndarray:
    g = g + _BIAS
    return (g[:, 0] << (2 * _SHIFT)) | (g[:, 1] << _SHIFT) | g[:, 2]


def cluster_labels(xyz: np.ndarray, radius: float, use_native: bool = True) -> np.ndarray:
    """(M,) component label per point (0..C-1) of the radius-grid graph of `xyz`, numbered in the order of
    their first cell by packed key. The compiled pass (native/csrc/segments.cpp grid_components) when available
    and the coordinates fit its packing; this numpy + scipy path is its reference (tested label for label)."""
    m = len(xyz)
    if m == 0:
        return np.zeros(0, np.int64)
    g = _grid(xyz, radius)
    keys = _pack(g)
    # Packing is linear while every coordinate stays inside its field (checked), so a neighbour's key is the
    # cell's key plus the packed offset, and the shifted keys stay sorted (a faster search).
    lo, hi = g.min(axis=0), g.max(axis=0)
    linear = bool((lo - 1 > -_BIAS).all() and (hi + 1 < _BIAS).all())
    kern = native.kernels() if use_native and linear else None
    if kern is not None:
        return kern.grid_components(torch.from_numpy(keys)).numpy()
    cells, first, inv = np.unique(keys, return_index=True, return_inverse=True)
    c = len(cells)
    cg = g[first]  # one grid coordinate per cell, in `cells` order
    rows, cols = [], []
    for off, delta in zip(_OFFSETS, _DELTAS):
        nk = cells + delta if linear else _pack(cg + off)
        pos = np.searchsorted(cells, nk)
        pos_c = np.minimum(pos, c - 1)
        hit = cells[pos_c] == nk
        rows.append(np.flatnonzero(hit))
        cols.append(pos_c[hit])
    r = np.concatenate(rows)
    k = np.concatenate(cols)
    graph = coo_matrix((np.ones(len(r), np.int8), (r, k)), shape=(c, c))
    _, cell_label = connected_components(graph, directed=False)
    return cell_label[inv.reshape(-1)].astype(np.int64)


def cell_majority(xyz: np.ndarray, flags: np.ndarray, radius: float) -> np.ndarray:
    """(M,) bool: `flags` where the flagged points are at least half of their radius-grid cell's points."""
    flags = np.asarray(flags, bool)
    if not flags.any():
        return flags
    _, cell = np.unique(_pack(_grid(xyz, radius)), return_inverse=True)
    cell = cell.reshape(-1)
    share = np.bincount(cell, weights=flags) / np.bincount(cell)
    return flags & (share[cell] >= 0.5)


def in_box(xyz: np.ndarray, lo: np.ndarray, hi: np.ndarray, idx: np.ndarray | None = None) -> np.ndarray:
    """The indices (of `idx`, in its order, when given; else of every point, ascending) whose points lie in [lo, hi],
    one axis at a time, each test on the points the previous kept: a whole (N, 3) comparison reduced along its
    rows costs several times more on a large cloud."""
    if idx is None:
        idx = np.flatnonzero((xyz[:, 0] >= lo[0]) & (xyz[:, 0] <= hi[0]))
    else:
        idx = np.asarray(idx, np.int64)
        v = xyz[idx, 0]
        idx = idx[(v >= lo[0]) & (v <= hi[0])]
    for a in (1, 2):
        v = xyz[idx, a]
        idx = idx[(v >= lo[a]) & (v <= hi[a])]
    return idx


X_BLOCK = 4096  # points per block of an XBlocks index


class XBlocks:
    """Where in a cloud's order the points with x in [lo, hi] can lie, from its blocks of X_BLOCK points: the
    running maximum of x over the blocks up to each one and the minimum over the blocks from each one on. The
    bounds are safe in any order and tight in a fused cloud's (ascending voxel key, x first: scene/fusion.py),
    where a box query then reads the slab of its x range, not the whole cloud."""

    def __init__(self, x: np.ndarray):
        x = np.asarray(x)
        self.n = len(x)
        starts = np.arange(0, self.n, X_BLOCK)
        if not self.n:
            self.upto_max = self.from_min = np.zeros(0, np.float64)
            return
        self.upto_max = np.maximum.accumulate(np.maximum.reduceat(x, starts).astype(np.float64))
        self.from_min = np.minimum.accumulate(np.minimum.reduceat(x, starts).astype(np.float64)[::-1])[::-1]

    def span(self, lo: float, hi: float) -> tuple[int, int]:
        """[start, stop) of the points that may have x in [lo, hi]: before it every block's points are below lo,
        from it on above hi."""
        first = int(np.searchsorted(self.upto_max, lo, "left"))
        end = int(np.searchsorted(self.from_min, hi, "right"))
        return min(first * X_BLOCK, self.n), min(max(end, first) * X_BLOCK, self.n)


def box_points(xyz: np.ndarray, blocks: XBlocks, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """in_box(xyz, lo, hi) read from the slab `blocks` bounds: the same indices, ascending."""
    a, b = blocks.span(float(lo[0]), float(hi[0]))
    return in_box(xyz[a:b], lo, hi) + a


def apart(xyz: np.ndarray, selected: np.ndarray, candidates: np.ndarray, radius: float) -> np.ndarray:
    """(C,) bool per candidate point index: whether its component of the radius-grid graph of the selected
    and candidate points together holds no selected point. `selected`, `candidates`: disjoint point indices."""
    selected, candidates = np.asarray(selected, np.int64), np.asarray(candidates, np.int64)
    if candidates.size == 0 or selected.size == 0:
        return np.ones(candidates.size, bool)
    lab = cluster_labels(xyz[np.concatenate([selected, candidates])], radius)
    joined = np.zeros(int(lab.max()) + 1, bool)
    joined[lab[:selected.size]] = True
    return ~joined[lab[selected.size:]]


_ALL_DELTAS = np.concatenate([[0], _DELTAS, -_DELTAS])  # the 27 cells around a cell, packed
NORMAL_AGREE = 0.7       # |cos| between a point's normal and a patch's plane normal that counts as lying along it
CONTINUE_MIN_POINTS = 5  # coplanar points beyond a patch that make it part of a surface running on
RUN_ON_SHARE = 0.5       # ... and at least this share of the patch's own points


def continuing_surface(xyz: np.ndarray, normals: np.ndarray, segments: np.ndarray, region: np.ndarray,
                       around: Callable[[np.ndarray, np.ndarray], np.ndarray], reach: float, radius: float,
                       tol: float, width: float = 0.0, min_points: int = CONTINUE_MIN_POINTS) -> np.ndarray:
    """(M,) bool per point of `region` (point indices): whether its geometric segment (`segments`, per cloud
    point), within the region, is a flat patch of a surface that runs on beyond the region.
    - flat: PART_MIN_POINTS points or more, spread at most `tol` off their best plane (least principal axis)
      and at least `width` across it (middle axis): a panel, not the narrow face of a bar;
    - runs on: at least `min_points`, and RUN_ON_SHARE of the patch's points, of the points outside the region
      within `reach` of its box (`around(lo, hi)`: the point indices in a box, as in_box) lie within `tol` of
      the patch's plane with normals along it (NORMAL_AGREE), are reached from the patch (a `radius`-grid
      component of the region's flat patches and the outside points on their planes) and lie more than
      `radius` outside the region's box.
    The box is read only when the region has a flat patch.
    The patch of a door a handle's labels bled onto, not the handle standing off it."""
    region = np.asarray(region, np.int64)
    if region.size == 0:
        return np.zeros(region.size, bool)
    ids, inv = np.unique(segments[region], return_inverse=True)
    inv = inv.reshape(-1)
    k = len(ids)
    p = np.asarray(xyz[region], np.float64)
    count = np.bincount(inv, minlength=k).astype(np.float64)
    centre = np.stack([np.bincount(inv, weights=p[:, a], minlength=k) for a in range(3)], 1) / count[:, None]
    d = p - centre[inv]
    cov = np.stack([np.stack([np.bincount(inv, weights=d[:, a] * d[:, b], minlength=k) for b in range(3)], 1)
                    for a in range(3)], 1) / count[:, None, None]
    lam, vec = np.linalg.eigh(cov)  # ascending: [:, 0] off the plane, [:, 1] across it
    unit = vec[:, :, 0]
    flat = (np.sqrt(np.maximum(lam[:, 0], 0)) <= tol) & (np.sqrt(np.maximum(lam[:, 1], 0)) >= width) \
        & (count >= PART_MIN_POINTS)
    if not flat.any():
        return np.zeros(region.size, bool)
    lo, hi = p.min(axis=0), p.max(axis=0)
    outside = np.setdiff1d(around(lo - reach, hi + reach), region)
    q, nq = np.asarray(xyz[outside], np.float64), np.asarray(normals[outside], np.float64)
    beyond = np.ones(len(q), bool)
    beyond[in_box(q, lo - radius, hi + radius)] = False
    fl = np.flatnonzero(flat)
    on = (np.abs(nq @ unit[fl].T) >= NORMAL_AGREE) \
        & (np.abs(q @ unit[fl].T - np.einsum("ij,ij->i", centre[fl], unit[fl])) <= tol)  # (Q, F): on j's plane
    qi, fj = np.nonzero(on)
    if qi.size < min_points:
        return np.zeros(region.size, bool)
    # one grid-component pass over the panels' points and the outside points on any panel's plane: a panel
    # reaches the outside points on its plane that share a component with one of its points
    used = np.unique(qi)
    keep = flat[inv]
    lab = cluster_labels(np.concatenate([p[keep], q[used]]), radius)
    own, beyond_lab = lab[:int(keep.sum())], lab[int(keep.sum()):]
    span = int(lab.max()) + 1
    reach_keys = np.unique(inv[keep].astype(np.int64) * span + own)  # (panel, component) pairs
    seg = fl[fj]
    hit = np.isin(seg * span + beyond_lab[np.searchsorted(used, qi)], reach_keys) & beyond[qi]
    runs_on = flat & (np.bincount(seg[hit], minlength=k) >= np.maximum(min_points, RUN_ON_SHARE * count))
    return runs_on[inv]


def split_labels(coarse: np.ndarray, fine: np.ndarray, min_points: int = 5) -> np.ndarray:
    """(M,) labels 0..R-1: each `coarse` component, or its pieces (its points' distinct `fine` labels) where
    they part it into instances (module docstring: SPLIT_SHARE, SPLIT_COVER, pieces of `min_points` at least)."""
    if coarse.size == 0:
        return coarse
    n_fine = int(fine.max()) + 1
    pieces, piece, size = np.unique(coarse * n_fine + fine, return_inverse=True, return_counts=True)
    piece = piece.reshape(-1)
    owner = pieces // n_fine                       # each piece's coarse component
    n_comp = np.bincount(coarse)
    big = size >= np.maximum(min_points, SPLIT_SHARE * n_comp[owner])
    n_big = np.bincount(owner, weights=big, minlength=len(n_comp))
    cover = np.bincount(owner, weights=size * big, minlength=len(n_comp))
    parted = (n_big >= 2) & (cover >= SPLIT_COVER * n_comp)
    key = np.where(parted[coarse], len(n_comp) + piece, coarse)
    return np.unique(key, return_inverse=True)[1].reshape(-1).astype(np.int64)


def _kept(lab: np.ndarray, weights: np.ndarray, min_points: int, max_regions: int
          ) -> tuple[list[int], np.ndarray, np.ndarray]:
    """(labels of the regions kept, best first; mass and size per label)."""
    n_lab = int(lab.max()) + 1
    mass = np.bincount(lab, weights=weights, minlength=n_lab)
    size = np.bincount(lab, minlength=n_lab)
    order = np.argsort(-mass, kind="stable")
    keep = [int(i) for i in order if size[i] >= min_points] or [int(order[0])]
    return keep[:max_regions], mass, size


def part_kept(pts: np.ndarray, coarse: np.ndarray, weights: np.ndarray, split_radius: float, min_points: int,
              max_regions: int) -> np.ndarray:
    """split_labels(coarse, cluster_labels(pts, split_radius)) as far as the kept regions can tell: only the
    components that the kept regions come from are labelled at the finer grid, repeated until every kept region
    comes from one (a component ranked below the kept regions has pieces of no more mass, so they rank below
    too). The same kept regions as parting every component, with the finer grid's work on a few of them."""
    fine = np.zeros(len(coarse), np.int64)  # one piece per component until it is labelled
    done = np.zeros(int(coarse.max()) + 1, bool)
    lab = coarse
    while True:
        keep = _kept(lab, weights, min_points, max_regions)[0]
        owner = np.zeros(int(lab.max()) + 1, np.int64)
        owner[lab] = coarse
        todo = np.unique(owner[keep])
        todo = todo[~done[todo]]
        if todo.size == 0:
            return lab
        inside = np.isin(coarse, todo)
        fine[inside] = cluster_labels(pts[inside], split_radius)
        done[todo] = True
        lab = split_labels(coarse, fine, min_points)


def find_regions(xyz: np.ndarray, scores: np.ndarray, selected: np.ndarray, threshold: float,
                 radius: float = 0.03, min_points: int = 5, max_regions: int = 20,
                 split_radius: float | None = None) -> list[Region]:
    """Connected regions of the selected points, best (largest score mass) first; `split_radius` (below
    `radius`) parts touching instances (module docstring)."""
    selected = np.asarray(selected, np.int64)
    if selected.size == 0:
        return []
    pts = np.asarray(xyz[selected], np.float64)
    s = np.nan_to_num(np.asarray(scores[selected], np.float64), nan=threshold)
    weights = np.maximum(s - threshold, 0.0) + 1e-3
    lab = cluster_labels(pts, radius)
    if split_radius is not None and split_radius < radius and lab.max() < len(lab) - 1:
        lab = part_kept(pts, lab, weights, split_radius, min_points, max_regions)
    keep, mass, size = _kept(lab, weights, min_points, max_regions)
    # One stable sort groups the points by label, so each region is a slice (no per-region full scans).
    by_label = np.argsort(lab, kind="stable")
    starts = np.concatenate([[0], np.cumsum(size)])
    regions = []
    for i in keep:
        members = by_label[starts[i]:starts[i + 1]]
        p = pts[members]
        lo, hi = p.min(axis=0), p.max(axis=0)
        regions.append(Region(point_indices=selected[members], score=float(mass[i]),
                              centroid=p.mean(axis=0), extent=hi - lo))
    return regions


def best_part(parts: np.ndarray, scores: np.ndarray, min_points: int = PART_MIN_POINTS,
              preferred: np.ndarray | None = None) -> np.ndarray | None:
    """(M,) bool mask of a region's points on its best part, or None when the region stays whole.

    `parts`: (M,) int decoded part (vocabulary entry) per point; `scores`: (M,) their scores. The best part is
    the one of at least `min_points` points with the highest mean score (ties: the lower label); the region
    stays whole when it decodes to one part only or no part reaches `min_points`. `preferred`: labels that
    compete alone when one of them reaches `min_points` (the grasping parts of a hand-over request)."""
    parts = np.asarray(parts)
    if parts.size == 0:
        return None
    labels, inv, count = np.unique(parts, return_inverse=True, return_counts=True)
    if len(labels) < 2:
        return None
    inv = inv.reshape(-1)
    mean = np.bincount(inv, weights=np.asarray(scores, np.float64), minlength=len(labels)) / count
    ok = count >= min_points
    if not ok.any():
        return None
    if preferred is not None and (ok & np.isin(labels, preferred)).any():
        ok &= np.isin(labels, preferred)
    best = int(np.flatnonzero(ok)[np.argmax(mean[ok])])
    keep = inv == best
    return None if keep.all() else keep


def strong_regions(regions: list[Region], share: float, min_points: int = PART_MIN_POINTS) -> list[Region]:
    """The regions (order kept) whose mean score excess (score mass / points) is at least `share` times the
    highest among those of `min_points` points or more (of all regions when none is that large); every region
    when `share` <= 0 or there are fewer than two."""
    if share <= 0 or len(regions) < 2:
        return list(regions)
    mean = np.array([r.score / max(len(r.point_indices), 1) for r in regions])
    big = np.array([len(r.point_indices) >= min_points for r in regions])
    ref = float(mean[big].max() if big.any() else mean.max())
    return [r for r, m in zip(regions, mean) if m >= share * ref]
