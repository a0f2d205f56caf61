"""Serialisation orders of DriveMamba's B-Mamba layers (the paper's hybrid spatiotemporal scan).

A Mamba layer reads a sequence, so every B-Mamba layer first puts its set of tokens in an order,
and which order matters (paper, "Hybrid Spatiotemporal Scan", Tab. scan). This module owns those
orders and nothing else: each order function returns a permutation ``perm`` [batch, L] int64,

    sorted = apply_order(tokens, perm)      # sorted[:, k] = tokens[:, perm[:, k]]
    out    = layer(sorted)
    out    = undo_order(out, perm)          # every token back in its original slot

Orders (``Order`` holds the names a config uses):

- ``horizontal`` / ``vertical``: horizontal-first / vertical-first on the BEV grid (alternated
  across blocks for view correspondence learning).
- ``ego_l2g``: ego-centric local-to-global, the appendix's spiral index on the BEV grid.
- ``trajectory_l2g``: trajectory-centric local-to-global, by the paper's importance w_i of each
  token with respect to the ego's interpolated future waypoints (task relation modelling).
- ``spatial_first`` / ``temporal_first``: for memory tokens that carry a frame index.

How every order is computed: one integer (int64) key per token, made unique by folding in the
token's original index (``key = primary * L + index``), then ``torch.argsort``. Ties in the
primary key (two tokens in one BEV cell, equal importance) are thus broken by the original
index, deterministically, without relying on a stable sort; the whole thing is a handful of
tensor operations with no loop over tokens and no data-dependent Python branch, so it traces and
exports to ONNX (TopK, GatherElements, ScatterElements).

Validity: memory slots can be empty. Every order takes ``valid`` [batch, L] bool (None = all
valid); invalid tokens go to the end of the sequence, among themselves in their original index
order, and their (garbage) positions and frames influence nothing.

Conventions (DESIGN.md): ego frame, x forward, y left, metres. Only x and y of a position are
used (a [.., 3] position is fine: z is ignored).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import torch
from torch import Tensor


class Order(StrEnum):
    """Names of the orders, as a config spells them."""

    HORIZONTAL = "horizontal"
    VERTICAL = "vertical"
    EGO_L2G = "ego_l2g"
    TRAJECTORY_L2G = "trajectory_l2g"
    SPATIAL_FIRST = "spatial_first"
    TEMPORAL_FIRST = "temporal_first"


# Orders that depend only on a token's BEV cell; the memory orders use one of them as their
# spatial part.
CELL_ORDERS = (Order.HORIZONTAL, Order.VERTICAL, Order.EGO_L2G)

# trajectory_l2g sorts by (1 - w_i) quantised to this many steps: float32 resolves 1 - w to
# ~6e-8 near w = 0, so 2^20 steps lose no order that float32 can express, and equal w's (equal
# distances) get equal keys and fall back to the original index.
IMPORTANCE_STEPS = 2**20


# ----------------------------------------------------------------------------- the BEV grid


@dataclass(frozen=True)
class BevGrid:
    """The BEV grid the cell-based orders use: n_x x n_y cells over [x_min, x_max] x [y_min, y_max].

    The default is the paper's 50 x 50 grid over the map/planning range of DESIGN.md (x in
    [-30, 30], y in [-15, 15]), so the ego (the origin) sits at the centre of the grid.
    """

    n_x: int = 50
    n_y: int = 50
    x_min: float = -30.0
    x_max: float = 30.0
    y_min: float = -15.0
    y_max: float = 15.0

    @property
    def n_cells(self) -> int:
        return self.n_x * self.n_y

    def cells(self, xy: Tensor) -> tuple[Tensor, Tensor]:
        """Cell indices (ix, iy), each [batch, L] int64, of positions xy [batch, L, >=2].

        Positions outside the range clamp to the border cells (a token beyond the range still
        has to go somewhere, and the nearest border cell keeps it next to its neighbours).
        """
        fx = (xy[..., 0] - self.x_min) / (self.x_max - self.x_min) * self.n_x
        fy = (xy[..., 1] - self.y_min) / (self.y_max - self.y_min) * self.n_y
        # clamp in float before the cast so that far-away positions cannot overflow int64
        ix = torch.floor(fx).clamp(0, self.n_x - 1).long()
        iy = torch.floor(fy).clamp(0, self.n_y - 1).long()
        return ix, iy


DEFAULT_GRID = BevGrid()


# ----------------------------------------------------------------------------- the sort itself


def _argsort_keys(primary: Tensor, valid: Tensor | None) -> Tensor:
    """The permutation that sorts tokens by int64 primary [batch, L] ascending, ties by index.

    Invalid tokens get a primary one above the largest valid one, so they all land at the end,
    in index order; their own primary (from garbage positions) is never looked at.
    """
    batch, length = primary.shape
    index = torch.arange(length, device=primary.device, dtype=torch.int64).expand(batch, length)
    if valid is not None:  # a branch on the argument, not on data: fine for tracing
        primary = torch.where(valid, primary, torch.zeros_like(primary))
        last = primary.amax(dim=1).amax(dim=0) + 1  # one bound for the whole batch: keys only need to be ordered
        primary = torch.where(valid, primary, last.expand_as(primary))
    # unique keys: equal primaries are ordered by the original index, with no need for stability
    key = primary * length + index
    return torch.argsort(key, dim=-1)


# ----------------------------------------------------------------------------- spatial orders


def horizontal_first(xy: Tensor, valid: Tensor | None = None, grid: BevGrid = DEFAULT_GRID) -> Tensor:
    """Horizontal-first: rows of the BEV grid, each read along x, stacked along y.

    "Horizontal" is the BEV x axis (forward), "vertical" the BEV y axis (left), as the paper's
    "arranging horizontal tokens by X-axis BEV location then stacking them vertically" reads:
    picture the BEV with x pointing right and y pointing up. A row is the cells of one y cell
    index iy; within a row tokens go by ascending x cell ix (rear to front); rows go by ascending
    iy (right to left). Tokens in one cell keep their original index order.
    """
    ix, iy = grid.cells(xy)
    return _argsort_keys(iy * grid.n_x + ix, valid)


def vertical_first(xy: Tensor, valid: Tensor | None = None, grid: BevGrid = DEFAULT_GRID) -> Tensor:
    """Vertical-first, the transpose of horizontal-first: columns of one x cell ix, each read by
    ascending y cell iy (right to left), stacked by ascending ix (rear to front)."""
    ix, iy = grid.cells(xy)
    return _argsort_keys(ix * grid.n_y + iy, valid)


def spiral_index(i: Tensor, j: Tensor, n_i: int, n_j: int) -> Tensor:
    """The appendix's spiral index k of cell (i, j) on an n_i x n_j grid (int64 tensors in, out).

    For a square grid (n_i = n_j = N) this is the paper's formula exactly, with the paper's
    (x, y) = (i, j): the ring l = min(x, y, N-1-x, N-1-y), and

        k = 4l(N-l) + (y-l)                          if x = l
            4l(N-l) + (N-2l-1) + (x-l)               if y = N-1-l
            4l(N-l) + 2(N-2l-1) + (N-1-l-y)          if x = N-1-l
            4l(N-l) + 3(N-2l-1) + (N-1-l-x)          if y = l

    with the cases taken in that order where they overlap (the corners). k = 0 at (0, 0) and k
    runs along the border ring by ring inwards, ending at the centre. For a rectangular grid the
    same walk is used: 4l(N-l), the number of cells outside ring l, becomes 2l(n_i+n_j-2l), and
    the side lengths N-2l-1 become n_j-2l-1 (sides along j) and n_i-2l-1 (sides along i).
    """
    ring = torch.minimum(torch.minimum(i, j), torch.minimum(n_i - 1 - i, n_j - 1 - j))
    start = 2 * ring * (n_i + n_j - 2 * ring)  # cells in the rings outside this one
    side_j = n_j - 2 * ring - 1  # the paper's N-2l-1 for the sides x = l and x = N-1-l
    side_i = n_i - 2 * ring - 1  # ... and for the sides y = N-1-l and y = l
    first = start + (j - ring)
    second = start + side_j + (i - ring)
    third = start + side_j + side_i + (n_j - 1 - ring - j)
    fourth = start + 2 * side_j + side_i + (n_i - 1 - ring - i)
    return torch.where(
        i == ring, first, torch.where(j == n_j - 1 - ring, second, torch.where(i == n_i - 1 - ring, third, fourth))
    )


def ego_centric_local_to_global(xy: Tensor, valid: Tensor | None = None, grid: BevGrid = DEFAULT_GRID) -> Tensor:
    """Ego-centric local-to-global: the spiral of the appendix, read from the centre outwards.

    The appendix's index k (``spiral_index``, with the paper's (x, y) = BEV cell (ix, iy)) starts
    at the rear-right corner cell and runs ring by ring inwards to the centre. Local-to-global
    means ego first, and the ego sits at the centre of the grid (for a range symmetric about the
    origin, as the default), so this returns tokens by *descending* k: the centre cell first,
    then ring after ring outwards (each ring walked backwards), the border last. Tokens in one
    cell keep their original index order.
    """
    ix, iy = grid.cells(xy)
    k = spiral_index(ix, iy, grid.n_x, grid.n_y)
    return _argsort_keys(grid.n_cells - 1 - k, valid)


def interpolate_waypoints(waypoints: Tensor, n_interp: int = 30) -> Tensor:
    """The ego's path psi' [batch, n_interp, 2] from its future waypoints [batch, T_e, 2].

    The polyline starts at the ego origin (0, 0), the ego's position now, followed by the T_e
    waypoints; n_interp points are spread evenly over it in time, i.e. uniformly in the polyline's
    parameter (the waypoints are equally spaced in time, 0.5 s apart), both ends included: the
    first point is the origin, the last the final waypoint. Linear interpolation between
    neighbouring vertices, with constant indices, so it exports as Gather and arithmetic.
    """
    batch, n_wp, _ = waypoints.shape
    path = torch.cat([waypoints.new_zeros(batch, 1, 2), waypoints[..., :2]], dim=1)  # [B, T_e+1, 2]
    t = torch.linspace(0.0, float(n_wp), n_interp, device=waypoints.device, dtype=waypoints.dtype)
    lower = torch.floor(t).long().clamp(max=n_wp - 1)  # the segment each point falls in
    frac = (t - lower.to(t.dtype))[None, :, None]
    return path[:, lower] * (1 - frac) + path[:, lower + 1] * frac


def trajectory_importance(xy: Tensor, waypoints: Tensor, n_interp: int = 30, valid: Tensor | None = None) -> Tensor:
    """The paper's importance w_i [batch, L] of each token for the trajectory-centric scan.

        w_i = 1 - min_j ||P_i - psi'_j|| / max_i (min_j ||P_i - psi'_j||)

    with P_i the token's BEV position (x, y) and psi' the interpolated path
    (``interpolate_waypoints``, starting at the ego origin). The max runs over the valid tokens
    of each sample; invalid tokens get w = 0. When every valid token lies on the path the max is
    0 and so is every distance: the division is guarded, and all of them get w = 1.
    """
    path = interpolate_waypoints(waypoints.to(xy.dtype), n_interp)  # [B, T', 2]
    # [B, L]: distance to the nearest path point. Broadcast differences rather than cdist, whose
    # algorithm switches on the sizes (a shape guard that breaks export with a dynamic L).
    dist = (xy[..., None, :2] - path[:, None]).norm(dim=-1).amin(dim=-1)
    if valid is not None:
        dist = torch.where(valid, dist, torch.zeros_like(dist))  # keeps garbage out of the max
    largest = dist.amax(dim=-1, keepdim=True).clamp(min=torch.finfo(dist.dtype).tiny)
    importance = 1 - dist / largest
    if valid is not None:
        importance = torch.where(valid, importance, torch.zeros_like(importance))
    return importance


def trajectory_centric_local_to_global(
    xy: Tensor, waypoints: Tensor, n_interp: int = 30, valid: Tensor | None = None
) -> Tensor:
    """Trajectory-centric local-to-global: tokens by descending importance w_i (the closest
    in-path token first). Equal importances (quantised to IMPORTANCE_STEPS) keep their original
    index order."""
    importance = trajectory_importance(xy, waypoints, n_interp, valid)
    primary = torch.round((1 - importance).clamp(0, 1) * IMPORTANCE_STEPS).long()
    return _argsort_keys(primary, valid)


# ----------------------------------------------------------------------------- memory orders


def _cell_key(xy: Tensor, spatial: Order | str, grid: BevGrid) -> Tensor:
    """The primary key [batch, L] of a cell-based spatial order (without the index tie-break)."""
    spatial = Order(spatial)
    ix, iy = grid.cells(xy)
    if spatial == Order.HORIZONTAL:
        return iy * grid.n_x + ix
    if spatial == Order.VERTICAL:
        return ix * grid.n_y + iy
    if spatial == Order.EGO_L2G:
        return grid.n_cells - 1 - spiral_index(ix, iy, grid.n_x, grid.n_y)
    raise ValueError(f"the spatial part of a memory order must be one of {[o.value for o in CELL_ORDERS]}")


def spatial_first(
    xy: Tensor,
    frame: Tensor,
    valid: Tensor | None = None,
    spatial: Order | str = Order.HORIZONTAL,
    grid: BevGrid = DEFAULT_GRID,
) -> Tensor:
    """Spatial-first for memory tokens: each frame's tokens in the spatial order, frames stacked.

    frame [batch, L] int: 0 = the current frame, 1..T = older ones. Frames go by ascending index
    (the current frame first, the oldest last; the B-Mamba reads both directions, so the other
    way round would only swap its two branches). Within a frame, tokens go by the ``spatial``
    order's cell key (horizontal, vertical or ego_l2g), ties by original index.
    """
    cell = _cell_key(xy, spatial, grid)
    return _argsort_keys(frame.long().clamp(min=0) * grid.n_cells + cell, valid)


def temporal_first(
    xy: Tensor,
    frame: Tensor,
    valid: Tensor | None = None,
    spatial: Order | str = Order.HORIZONTAL,
    grid: BevGrid = DEFAULT_GRID,
) -> Tensor:
    """Temporal-first for memory tokens: for each spatial position, its tokens across frames, then
    the positions stacked in the ``spatial`` order.

    A "spatial position" is a BEV cell: memory tokens are top-k queries re-selected each frame,
    so there is no slot identity across frames, and the cell is what tokens of different frames
    can share. Within a cell, tokens go by ascending frame index (current first), then original
    index.
    """
    cell = _cell_key(xy, spatial, grid)
    frame = frame.long().clamp(min=0)
    if valid is not None:
        frame = torch.where(valid, frame, torch.zeros_like(frame))  # garbage frames must not set the bound
    n_frames = frame.amax(dim=1).amax(dim=0) + 1  # a tensor: the bound comes from the data, no static T needed
    return _argsort_keys(cell * n_frames + frame, valid)


# ----------------------------------------------------------------------------- dispatch and use


def scan_order(
    order: Order | str,
    xy: Tensor,
    valid: Tensor | None = None,
    *,
    waypoints: Tensor | None = None,
    frame: Tensor | None = None,
    grid: BevGrid = DEFAULT_GRID,
    n_interp: int = 30,
    spatial: Order | str = Order.HORIZONTAL,
) -> Tensor:
    """The permutation [batch, L] of the order named ``order`` (an ``Order`` or its string).

    trajectory_l2g needs ``waypoints``; spatial_first and temporal_first need ``frame`` and use
    ``spatial`` for their spatial part. The branch is on the (static) name, not on data.
    """
    order = Order(order)
    if order == Order.HORIZONTAL:
        return horizontal_first(xy, valid, grid)
    if order == Order.VERTICAL:
        return vertical_first(xy, valid, grid)
    if order == Order.EGO_L2G:
        return ego_centric_local_to_global(xy, valid, grid)
    if order == Order.TRAJECTORY_L2G:
        if waypoints is None:
            raise ValueError("trajectory_l2g needs the ego's future waypoints")
        return trajectory_centric_local_to_global(xy, waypoints, n_interp, valid)
    if frame is None:
        raise ValueError(f"{order.value} needs the memory tokens' frame index")
    if order == Order.SPATIAL_FIRST:
        return spatial_first(xy, frame, valid, spatial, grid)
    return temporal_first(xy, frame, valid, spatial, grid)


def _expand_index(perm: Tensor, like: Tensor) -> Tensor:
    """perm [batch, L] broadcast to like's shape [batch, L, ...] for gather / scatter along dim 1."""
    return perm.reshape(perm.shape + (1,) * (like.dim() - 2)).expand_as(like)


def apply_order(tokens: Tensor, perm: Tensor) -> Tensor:
    """Tokens [batch, L, ...] (embeddings [B, L, C], masks [B, L], positions ...) in the order perm:
    out[:, k] = tokens[:, perm[:, k]].

    A gather of whole rows from the batch flattened ([B * L, ...] by one index [B * L]), not a
    gather along dim 1 with perm expanded to the tokens' shape: the same values, but it exports
    to one ONNX Gather that copies rows, where GatherElements / ScatterElements walk an index as
    large as the tokens element by element (~2 ms a call for nano in onnxruntime)."""
    batch, length = perm.shape
    offsets = torch.arange(batch, device=perm.device, dtype=perm.dtype).unsqueeze(1) * tokens.shape[1]
    rows = tokens.reshape(batch * tokens.shape[1], *tokens.shape[2:])
    return rows[(perm + offsets).reshape(-1)].reshape(batch, length, *tokens.shape[2:])


def undo_order(sorted_tokens: Tensor, perm: Tensor) -> Tensor:
    """The inverse of apply_order: each token back in its original slot (``apply_order`` by the
    inverse permutation, which costs one small scatter of indices)."""
    return apply_order(sorted_tokens, invert_order(perm))


def invert_order(perm: Tensor) -> Tensor:
    """The inverse permutation (the rank of each token in the order): inv[:, perm[:, k]] = k."""
    ranks = torch.arange(perm.shape[1], device=perm.device, dtype=perm.dtype).expand_as(perm)
    return torch.zeros_like(perm).scatter(1, perm, ranks)
