"""The serialisation orders: permutations, their inverse, tie-breaking, the paper's formulas
(the appendix's spiral index, the trajectory importance w_i), the memory orders, validity and
export."""

from __future__ import annotations

import math

import pytest
import torch

from drivemamba.model import scan_orders as so
from drivemamba.model.scan_orders import BevGrid, Order

# 3 x 3 cells of 2 m over [-3, 3] x [-3, 3]: cell centres at -2, 0, 2 on each axis
GRID3 = BevGrid(n_x=3, n_y=3, x_min=-3.0, x_max=3.0, y_min=-3.0, y_max=3.0)


def random_memory(batch=3, length=40, seed=0):
    """Positions on a coarse lattice (so that many tokens share a cell, some share a position),
    frame indices 0..3, a validity mask and waypoints."""
    gen = torch.Generator().manual_seed(seed)
    xy = torch.randint(-4, 5, (batch, length, 2), generator=gen).float() * 7.5
    xy[:, 1] = xy[:, 0]  # exact duplicates
    frame = torch.randint(0, 4, (batch, length), generator=gen)
    valid = torch.rand(batch, length, generator=gen) > 0.3
    waypoints = torch.cumsum(torch.rand(batch, 6, 2, generator=gen) * torch.tensor([3.0, 1.0]), dim=1)
    return xy, frame, valid, waypoints


def all_orders(xy, frame, valid, waypoints, grid=so.DEFAULT_GRID):
    """Every order (the memory ones with every spatial part), by name."""
    orders = {}
    for order in (Order.HORIZONTAL, Order.VERTICAL, Order.EGO_L2G, Order.TRAJECTORY_L2G):
        orders[order.value] = so.scan_order(order, xy, valid, waypoints=waypoints, grid=grid)
    for order in (Order.SPATIAL_FIRST, Order.TEMPORAL_FIRST):
        for spatial in so.CELL_ORDERS:
            perm = so.scan_order(order, xy, valid, frame=frame, spatial=spatial, grid=grid)
            orders[f"{order.value}/{spatial.value}"] = perm
    return orders


def is_permutation(perm: torch.Tensor) -> bool:
    expected = torch.arange(perm.shape[1]).expand_as(perm)
    return perm.dtype == torch.int64 and torch.equal(perm.sort(dim=-1).values, expected)


# ----------------------------------------------------------------------------- permutations


@pytest.mark.parametrize("with_valid", [False, True])
def test_every_order_is_a_permutation(with_valid):
    xy, frame, valid, waypoints = random_memory()
    orders = all_orders(xy, frame, valid if with_valid else None, waypoints)
    assert len(orders) == 10
    for name, perm in orders.items():
        assert perm.shape == (3, 40), name
        assert is_permutation(perm), name
    # and the orders really differ from one another and from the identity
    distinct = {tuple(perm.flatten().tolist()) for perm in orders.values()}
    assert len(distinct) == len(orders)
    assert not any(torch.equal(perm, torch.arange(40).expand(3, 40)) for perm in orders.values())


def test_undo_of_apply_is_identity_for_tokens_and_masks():
    xy, frame, valid, waypoints = random_memory()
    tokens = torch.randn(3, 40, 5)
    for name, perm in all_orders(xy, frame, valid, waypoints).items():
        ordered = so.apply_order(tokens, perm)
        # apply_order is the gather it claims to be: ordered[b, k] = tokens[b, perm[b, k]]
        for b in range(3):
            torch.testing.assert_close(ordered[b], tokens[b, perm[b]])
        assert torch.equal(so.undo_order(ordered, perm), tokens), name
        mask = so.apply_order(valid, perm)
        assert mask.dtype == torch.bool
        assert torch.equal(so.undo_order(mask, perm), valid), name
        assert torch.equal(so.invert_order(perm), torch.argsort(perm, dim=-1)), name


def test_ties_are_broken_by_original_index():
    # every token in one cell (and at one distance from the path): the order is the identity
    xy = torch.tensor([1.0, -0.5]).expand(2, 9, 2).clone()
    waypoints = torch.tensor([[5.0, 0.0], [10.0, 0.0]]).expand(2, 2, 2)
    frame = torch.zeros(2, 9, dtype=torch.int64)
    for name, perm in all_orders(xy, frame, None, waypoints).items():
        assert torch.equal(perm, torch.arange(9).expand(2, 9)), name

    # the general case against a plain Python sort on (row, column, index)
    xy, _, _, _ = random_memory(batch=1, length=60, seed=3)
    grid = so.DEFAULT_GRID

    def cell(value, low, high, n):
        return min(max(math.floor((value - low) / (high - low) * n), 0), n - 1)

    ix = [cell(x, grid.x_min, grid.x_max, grid.n_x) for x in xy[0, :, 0].tolist()]
    iy = [cell(y, grid.y_min, grid.y_max, grid.n_y) for y in xy[0, :, 1].tolist()]
    expected = sorted(range(60), key=lambda t: (iy[t], ix[t], t))
    assert so.horizontal_first(xy)[0].tolist() == expected
    expected = sorted(range(60), key=lambda t: (ix[t], iy[t], t))
    assert so.vertical_first(xy)[0].tolist() == expected
    assert len(set(zip(ix, iy, strict=True))) < 40  # there were ties to break


def test_grid_cells_and_clamping():
    grid = BevGrid(n_x=4, n_y=2, x_min=0.0, x_max=8.0, y_min=-1.0, y_max=1.0)
    xy = torch.tensor([[[0.0, -1.0], [1.99, 0.0], [2.0, 0.99], [7.99, -0.01], [-50.0, 30.0], [1e9, -1e9]]])
    ix, iy = grid.cells(xy)
    assert ix.tolist() == [[0, 0, 1, 3, 0, 3]]
    assert iy.tolist() == [[0, 1, 1, 0, 1, 0]]
    assert ix.dtype == iy.dtype == torch.int64


# ----------------------------------------------------------------------------- horizontal, vertical


def test_horizontal_and_vertical_first_on_a_3x3_arrangement():
    # nine tokens, one per cell, in a scrambled order; (x, y) = cell centres
    positions = [(0, 2), (-2, -2), (2, 0), (0, -2), (-2, 2), (2, 2), (-2, 0), (0, 0), (2, -2)]
    xy = torch.tensor(positions, dtype=torch.float32)[None]
    # horizontal-first: rows of one y (right to left: y = -2, 0, 2), each read by x (rear to front)
    # row y=-2: (-2,-2)=1, (0,-2)=3, (2,-2)=8; row y=0: (-2,0)=6, (0,0)=7, (2,0)=2;
    # row y=2: (-2,2)=4, (0,2)=0, (2,2)=5
    assert so.horizontal_first(xy, grid=GRID3)[0].tolist() == [1, 3, 8, 6, 7, 2, 4, 0, 5]
    # vertical-first: columns of one x (rear to front), each read by y (right to left)
    # column x=-2: 1, 6, 4; column x=0: 3, 7, 0; column x=2: 8, 2, 5
    assert so.vertical_first(xy, grid=GRID3)[0].tolist() == [1, 6, 4, 3, 7, 0, 8, 2, 5]


# ----------------------------------------------------------------------------- the spiral


# The appendix's index k, written out from its formula, table[x][y]: ring 0 from (0, 0) along
# x = 0 (y rising), then y = N-1 (x rising), then x = N-1 (y falling), then y = 0 (x falling);
# then ring 1 from 4*1*(N-1) on, and so on to the centre.
SPIRAL_5 = [
    [0, 1, 2, 3, 4],
    [15, 16, 17, 18, 5],
    [14, 23, 24, 19, 6],
    [13, 22, 21, 20, 7],
    [12, 11, 10, 9, 8],
]
SPIRAL_6 = [
    [0, 1, 2, 3, 4, 5],
    [19, 20, 21, 22, 23, 6],
    [18, 31, 32, 33, 24, 7],
    [17, 30, 35, 34, 25, 8],
    [16, 29, 28, 27, 26, 9],
    [15, 14, 13, 12, 11, 10],
]


@pytest.mark.parametrize("table", [SPIRAL_5, SPIRAL_6], ids=["5x5", "6x6"])
def test_spiral_index_reproduces_the_appendix_formula(table):
    n = len(table)
    x, y = torch.meshgrid(torch.arange(n), torch.arange(n), indexing="ij")
    assert so.spiral_index(x, y, n, n).tolist() == table


@pytest.mark.parametrize("table", [SPIRAL_5, SPIRAL_6], ids=["5x5", "6x6"])
def test_ego_centric_order_reads_the_spiral_from_the_centre_out(table):
    n = len(table)
    grid = BevGrid(n_x=n, n_y=n, x_min=-n / 2, x_max=n / 2, y_min=-n / 2, y_max=n / 2)
    # one token per cell at its centre, in a scrambled order
    cells = [(x, y) for x in range(n) for y in range(n)]
    scramble = torch.randperm(n * n, generator=torch.Generator().manual_seed(n)).tolist()
    cells = [cells[s] for s in scramble]
    xy = torch.tensor([(x - n / 2 + 0.5, y - n / 2 + 0.5) for x, y in cells])[None]
    order = so.ego_centric_local_to_global(xy, grid=grid)[0].tolist()
    # descending k: the cell with k = n*n-1 (the centre) first, k = 0 (the corner) last
    assert [table[cells[t][0]][cells[t][1]] for t in order] == list(range(n * n - 1, -1, -1))
    if n == 5:  # odd grid: the ego's own cell comes first
        assert xy[0, order[0]].tolist() == [0.0, 0.0]


@pytest.mark.parametrize("shape", [(4, 6), (6, 4), (1, 5), (5, 1), (2, 7), (7, 3), (1, 1), (50, 50), (50, 25)])
def test_spiral_index_is_a_bijection_on_any_grid(shape):
    n_i, n_j = shape
    i, j = torch.meshgrid(torch.arange(n_i), torch.arange(n_j), indexing="ij")
    k = so.spiral_index(i, j, n_i, n_j)
    assert torch.equal(k.flatten().sort().values, torch.arange(n_i * n_j))
    assert k[0, 0] == 0
    # consecutive indices are neighbouring cells: it is a walk, not just any numbering
    where = torch.argsort(k.flatten())
    steps = torch.stack([where // n_j, where % n_j], dim=-1).diff(dim=0).abs().sum(dim=-1)
    assert bool((steps == 1).all())


# ----------------------------------------------------------------------------- trajectory-centric


def test_interpolated_path_starts_at_the_ego_origin():
    # an L-shaped path: origin -> (1, 0) -> (1, 1), five points evenly spread over the two segments
    path = so.interpolate_waypoints(torch.tensor([[[1.0, 0.0], [1.0, 1.0]]]), n_interp=5)
    expected = torch.tensor([[[0.0, 0.0], [0.5, 0.0], [1.0, 0.0], [1.0, 0.5], [1.0, 1.0]]])
    torch.testing.assert_close(path, expected)
    # the default: 30 points from the origin to the last of 6 waypoints straight ahead
    waypoints = torch.tensor([[[2.5 * (t + 1), 0.0] for t in range(6)]])
    path = so.interpolate_waypoints(waypoints)
    assert path.shape == (1, 30, 2)
    torch.testing.assert_close(path[0, :, 0], torch.arange(30) * 15.0 / 29)
    assert bool((path[0, :, 1] == 0).all())


def test_trajectory_importance_matches_a_hand_computed_example():
    # waypoints straight ahead along +x to 15 m; with 31 points the path is x = 0, 0.5, ..., 15
    waypoints = torch.tensor([[[2.5 * (t + 1), 0.0] for t in range(6)]])
    queries = torch.tensor([[[0.0, -14.0], [20.0, 0.0], [10.0, 0.5], [7.0, 3.0]]])
    # nearest path points: (0, 0) at 14 (the origin is on the path), (15, 0) at 5, (10, 0) at 0.5,
    # (7, 0) at 3; the largest of these is 14, so w = 1 - d / 14
    expected = torch.tensor([[0.0, 1 - 5 / 14, 1 - 0.5 / 14, 1 - 3 / 14]])
    w = so.trajectory_importance(queries, waypoints, n_interp=31)
    torch.testing.assert_close(w, expected)
    assert so.trajectory_centric_local_to_global(queries, waypoints, n_interp=31)[0].tolist() == [2, 3, 1, 0]

    # the paper's default of 30 points: the path points are 15/29 m apart, the order is the same
    w = so.trajectory_importance(queries, waypoints)
    d = [14.0, 5.0, math.hypot(10 - 15 * 19 / 29, 0.5), math.hypot(7 - 15 * 14 / 29, 3.0)]
    torch.testing.assert_close(w, torch.tensor([[1 - v / 14 for v in d]]))
    assert so.trajectory_centric_local_to_global(queries, waypoints)[0].tolist() == [2, 3, 1, 0]


def test_trajectory_importance_degenerate_and_invalid_cases():
    waypoints = torch.tensor([[[1.0, 0.0], [2.0, 0.0]]])
    # every query on the path: the max distance is 0, the division is guarded, all w = 1
    on_path = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [1.0, 0.0]]])
    w = so.trajectory_importance(on_path, waypoints, n_interp=3)
    assert torch.equal(w, torch.ones(1, 4))
    assert so.trajectory_centric_local_to_global(on_path, waypoints, n_interp=3)[0].tolist() == [0, 1, 2, 3]

    # an invalid token far away (or NaN) changes nothing for the valid ones and gets w = 0
    queries = torch.tensor([[[0.0, 4.0], [1e6, 1e6], [2.0, 1.0], [float("nan"), 0.0]]])
    valid = torch.tensor([[True, False, True, False]])
    w = so.trajectory_importance(queries, waypoints, n_interp=3, valid=valid)
    torch.testing.assert_close(w, torch.tensor([[0.0, 0.0, 0.75, 0.0]]))
    perm = so.trajectory_centric_local_to_global(queries, waypoints, n_interp=3, valid=valid)
    assert perm[0].tolist() == [2, 0, 1, 3]


# ----------------------------------------------------------------------------- memory orders


def test_spatial_first_and_temporal_first_on_a_small_memory():
    # tokens in three cells of GRID3 (row y = -2: x = -2, 0, 2) over frames 0 (current) to 2
    #            index:   0        1       2        3        4       5        6
    cells_and_frames = [(2, 1), (-2, 0), (0, 2), (-2, 2), (2, 0), (0, 0), (-2, 1)]
    xy = torch.tensor([(x, -2.0) for x, _ in cells_and_frames])[None]
    frame = torch.tensor([f for _, f in cells_and_frames])[None]
    # spatial-first: frame 0 (x = -2, 0, 2: 1, 5, 4), frame 1 (6, 0), frame 2 (3, 2)
    assert so.spatial_first(xy, frame, grid=GRID3)[0].tolist() == [1, 5, 4, 6, 0, 3, 2]
    # temporal-first: cell x = -2 (frames 0, 1, 2: 1, 6, 3), x = 0 (5, 2), x = 2 (4, 0)
    assert so.temporal_first(xy, frame, grid=GRID3)[0].tolist() == [1, 6, 3, 5, 2, 4, 0]
    # another spatial part, ego_l2g: by descending spiral index within a frame; on the 3 x 3 grid
    # the cells (x, y) = (0, -2), (2, -2), (-2, -2) have k = 7, 6, 0
    assert so.spatial_first(xy, frame, spatial="ego_l2g", grid=GRID3)[0].tolist() == [5, 4, 1, 0, 6, 2, 3]
    with pytest.raises(ValueError):
        so.spatial_first(xy, frame, spatial="trajectory_l2g", grid=GRID3)


# ----------------------------------------------------------------------------- validity


def test_invalid_tokens_go_last_and_do_not_disturb_the_valid_order():
    xy, frame, valid, waypoints = random_memory(seed=5)
    garbage_xy = xy.clone()
    garbage_xy[~valid] = torch.tensor([float("nan"), 1e9])
    garbage_frame = torch.where(valid, frame, torch.full_like(frame, 99))
    with_garbage = all_orders(garbage_xy, garbage_frame, valid, waypoints)
    for name, perm in with_garbage.items():
        for b in range(3):
            n_valid = int(valid[b].sum())
            order = perm[b].tolist()
            # the invalid ones at the end, in their original index order
            assert order[n_valid:] == torch.nonzero(~valid[b]).flatten().tolist(), name
            # the valid ones in the order they get when the invalid tokens are not there at all
            keep = torch.nonzero(valid[b]).flatten()
            alone = all_orders(xy[b : b + 1, keep], frame[b : b + 1, keep], None, waypoints[b : b + 1])[name]
            assert order[:n_valid] == keep[alone[0]].tolist(), name


# ----------------------------------------------------------------------------- dispatch and export


def test_scan_order_names_dispatch_to_the_functions():
    xy, frame, valid, waypoints = random_memory()
    assert [o.value for o in Order] == [
        "horizontal",
        "vertical",
        "ego_l2g",
        "trajectory_l2g",
        "spatial_first",
        "temporal_first",
    ]
    assert torch.equal(so.scan_order("horizontal", xy, valid), so.horizontal_first(xy, valid))
    assert torch.equal(so.scan_order("vertical", xy, valid), so.vertical_first(xy, valid))
    assert torch.equal(so.scan_order("ego_l2g", xy, valid), so.ego_centric_local_to_global(xy, valid))
    assert torch.equal(
        so.scan_order("trajectory_l2g", xy, valid, waypoints=waypoints),
        so.trajectory_centric_local_to_global(xy, waypoints, valid=valid),
    )
    assert torch.equal(
        so.scan_order("temporal_first", xy, valid, frame=frame, spatial="vertical"),
        so.temporal_first(xy, frame, valid, spatial="vertical"),
    )
    with pytest.raises(ValueError):
        so.scan_order("trajectory_l2g", xy)
    with pytest.raises(ValueError):
        so.scan_order("spatial_first", xy)
    with pytest.raises(ValueError):
        so.scan_order("diagonal", xy)


class _Reorder(torch.nn.Module):
    """A stand-in for a B-Mamba layer's wrapping: order, transform, restore."""

    def forward(self, tokens, xy, waypoints, frame, valid):
        perm = so.trajectory_centric_local_to_global(xy, waypoints, valid=valid)
        ordered = so.apply_order(tokens, perm) * 2.0
        memory = so.temporal_first(xy, frame, valid, spatial="ego_l2g")
        return perm, so.undo_order(ordered, perm), memory


def _export_inputs(length, seed):
    xy, frame, valid, waypoints = random_memory(batch=2, length=length, seed=seed)
    return torch.randn(2, length, 4), xy, waypoints, frame, valid


def test_torch_export_with_a_dynamic_length_matches_eager():
    length = torch.export.Dim("length", min=2)
    dynamic = ({1: length}, {1: length}, None, {1: length}, {1: length})
    program = torch.export.export(_Reorder(), _export_inputs(12, 0), dynamic_shapes=dynamic)
    inputs = _export_inputs(90, 1)  # another length: no shape or data was baked in
    for got, want in zip(program.module()(*inputs), _Reorder()(*inputs), strict=True):
        assert torch.equal(got, want)


def test_onnx_export(tmp_path):
    onnx = pytest.importorskip("onnx")
    path = tmp_path / "scan_orders.onnx"
    names = ["tokens", "xy", "waypoints", "frame", "valid"]
    torch.onnx.export(
        _Reorder(),
        _export_inputs(12, 0),
        str(path),
        input_names=names,
        output_names=["perm", "restored", "memory"],
        dynamic_axes={n: {1: "length"} for n in ("tokens", "xy", "frame", "valid", "perm", "restored", "memory")},
        opset_version=17,
        dynamo=False,
    )
    onnx.checker.check_model(onnx.load(str(path)))
    ort = pytest.importorskip("onnxruntime")
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    inputs = _export_inputs(33, 2)
    got = session.run(None, {n: t.numpy() for n, t in zip(names, inputs, strict=True)})
    for g, want in zip(got, _Reorder()(*inputs), strict=True):
        assert torch.equal(torch.from_numpy(g), want)
