"""Export to ONNX and the two runtimes: a real onnxruntime session against the PyTorch model."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest
import torch

from drivemamba.core.config import DriveMambaConfig
from drivemamba.export import onnx_export
from drivemamba.export.onnx_export import (
    EXTERNAL_DATA_BYTES,
    cached_export,
    check_batch_axis,
    export_onnx,
    graph_input_names,
    graph_output_names,
    needs_external_data,
    read_metadata,
    weight_bytes,
)
from drivemamba.export.runtime import OnnxRuntime, TorchRuntime
from drivemamba.model.drivemamba import DriveMamba, example_frame

# Agreement of onnxruntime and torch over 5 streamed frames: float32 kernels differ in summation
# order (convolutions, matmuls, the chunked against the native scan), and the memory carries the
# differences from frame to frame.
RTOL, ATOL = 1e-3, 1e-3
COMPARED = ("boxes", "agent_logits", "motion", "map_points", "map_logits", "plan", "plan_commanded", "depth")


def exported(variant: str, tmp_path_factory, scan: str = "plain", **overrides) -> tuple[DriveMamba, str]:
    torch.manual_seed(0)
    model = DriveMamba(DriveMambaConfig.variant(variant, **overrides)).eval()
    path = tmp_path_factory.mktemp("onnx") / f"{variant}-{scan}.onnx"
    return model, str(export_onnx(model, path, model_name=f"{variant}-test", scan=scan))


@pytest.fixture(scope="module")
def test_export(tmp_path_factory):
    return exported("test", tmp_path_factory)


@pytest.fixture(scope="module")
def test_export_fused(tmp_path_factory):
    return exported("test", tmp_path_factory, scan="fused")


def moving_frames(cfg, n, batch=1, seed=0, command=2):
    """n frames of ``batch`` streams driving forward 4 m a frame (each row its own images and pose)."""
    frames = []
    for k in range(n):
        f = {name: t.numpy() for name, t in example_frame(cfg, batch, seed=seed + k).items()}
        f["command"][:] = command
        if k:
            f["ego_to_global"] = frames[0]["ego_to_global"].copy()
            f["ego_to_global"][:, :3, 3] += 4.0 * k * f["ego_to_global"][:, :3, 0]
        frames.append(f)
    return frames


def assert_runtimes_agree(model: DriveMamba, path: str, frames: int = 5, batch: int = 1) -> None:
    onnx_rt, torch_rt = OnnxRuntime(path, threads=2), TorchRuntime(model)
    s_onnx, s_torch = onnx_rt.initial_state(batch), torch_rt.initial_state(batch)
    for k, frame in enumerate(moving_frames(model.cfg, frames, batch)):
        out_onnx, s_onnx = onnx_rt.step(frame, s_onnx)
        out_torch, s_torch = torch_rt.step(frame, s_torch)
        for name in COMPARED:
            np.testing.assert_allclose(out_onnx[name], out_torch[name], rtol=RTOL, atol=ATOL, err_msg=f"{name} @ {k}")
        np.testing.assert_array_equal(s_onnx["memory_valid"], s_torch["memory_valid"])
    assert s_onnx["memory_valid"].all()  # the memory filled up and was used


def test_the_file_is_valid_and_carries_its_metadata(test_export):
    model, path = test_export
    proto = onnx.load(path)
    onnx.checker.check_model(proto)
    assert [i.name for i in proto.graph.input] == graph_input_names(model.cfg)
    assert [o.name for o in proto.graph.output] == graph_output_names(model.cfg)
    ops = {n.op_type for n in proto.graph.node}
    assert not ops & {"Loop", "Scan", "If"}, ops  # no control flow on the hot path
    assert all(n.domain in ("", "ai.onnx") for n in proto.graph.node)  # stock operators only
    meta = read_metadata(path)
    assert meta["drivemamba.name"] == "test-test"
    assert DriveMambaConfig.from_dict(json.loads(meta["drivemamba.config"])) == model.cfg
    # the batch is one symbolic axis, first in every input and output
    assert meta["drivemamba.batch_size"] == "dynamic"
    for value in [*proto.graph.input, *proto.graph.output]:
        assert value.type.tensor_type.shape.dim[0].dim_param == "batch", value.name


@pytest.mark.parametrize("batch", [1, 2])
def test_onnxruntime_and_torch_agree_over_five_streamed_frames(test_export, batch):
    assert_runtimes_agree(*test_export, batch=batch)


def test_the_fused_scan_is_one_node_per_scan_and_agrees_with_torch(test_export_fused):
    model, path = test_export_fused
    proto = onnx.load(path)
    scans = [n for n in proto.graph.node if n.op_type == "SelectiveScan"]
    cfg = model.cfg
    layers = sum(x for x in (cfg.use_vcl, cfg.use_ltf, cfg.use_trm))
    assert len(scans) == 2 * layers * cfg.num_layers  # two directions per B-Mamba layer
    assert {n.domain for n in scans} == {"drivemamba"}
    assert {a.i for n in scans for a in n.attribute if a.name == "layout"} == {1}  # the model's rows
    convs = [n for n in proto.graph.node if n.op_type == "CausalConv1dSiLU"]
    assert len(convs) == len(scans) and not [
        n for n in proto.graph.node if n.op_type == "Conv" and n.name.startswith("node_conv1d")
    ]
    meta = read_metadata(path)
    assert (meta["drivemamba.scan"], meta["drivemamba.batch_size"]) == ("fused", "dynamic")
    assert_runtimes_agree(model, path)
    assert_runtimes_agree(model, path, frames=3, batch=2)


@pytest.mark.parametrize("scan", ["plain", "fused"])
def test_a_batch_of_three_streams_gives_each_stream_what_it_gets_alone(test_export, test_export_fused, scan):
    """Three streams (their own images, poses and commands) in one batch over four frames, the
    memory carried: each row equals that stream run alone with batch 1 on the same file."""
    model, path = test_export if scan == "plain" else test_export_fused
    runtime = OnnxRuntime(path, threads=2)
    assert runtime.info.batch_size is None
    streams = [moving_frames(model.cfg, 4, seed=10 * s, command=s % 3) for s in range(3)]
    alone = []
    for frames in streams:
        state, answers = runtime.initial_state(1), []
        for frame in frames:
            outputs, state = runtime.step(frame, state)
            answers.append((outputs, state))
        alone.append(answers)
    state = runtime.initial_state(3)
    for k in range(4):
        frame = {name: np.concatenate([frames[k][name] for frames in streams]) for name in streams[0][k]}
        outputs, state = runtime.step(frame, state)
        for s, answers in enumerate(alone):
            own_outputs, own_state = answers[k]
            for name in COMPARED:
                np.testing.assert_allclose(
                    outputs[name][s : s + 1], own_outputs[name], rtol=RTOL, atol=ATOL, err_msg=f"{name} @ {k}, row {s}"
                )
            for name, value in own_state.items():
                if value.dtype == bool:
                    np.testing.assert_array_equal(state[name][s : s + 1], value, err_msg=name)
                else:
                    np.testing.assert_allclose(state[name][s : s + 1], value, rtol=RTOL, atol=ATOL, err_msg=name)
    assert state["memory_valid"].all()
    assert not np.allclose(outputs["plan_commanded"][0], outputs["plan_commanded"][1])  # the rows differ


def test_the_runtime_refuses_arrays_off_the_contract(test_export):
    model, path = test_export
    runtime = OnnxRuntime(path, threads=1)
    frame = {name: t.numpy() for name, t in example_frame(model.cfg, 2).items()}
    with pytest.raises(ValueError, match="different batch sizes"):
        runtime.step(frame, runtime.initial_state(3))
    with pytest.raises(ValueError, match="missing"):
        runtime.step({k: v for k, v in frame.items() if k != "can_bus"}, runtime.initial_state(2))
    # a strided view of the right values runs (onnxruntime gets a contiguous copy)
    images = np.ascontiguousarray(np.swapaxes(frame["images"], 3, 4)).swapaxes(3, 4)
    assert not images.flags.c_contiguous
    outputs, _ = runtime.step(frame | {"images": images}, runtime.initial_state(2))
    expected, _ = runtime.step(frame, runtime.initial_state(2))
    np.testing.assert_array_equal(outputs["boxes"], expected["boxes"])


def test_onnxruntime_and_torch_agree_with_the_nano_models_plan_start_and_scan_range(tmp_path_factory):
    nano = DriveMambaConfig.variant("nano")
    overrides = dict(plan_init=nano.plan_init, scan_range=nano.scan_range)
    assert overrides != dict(plan_init="zero", scan_range=None)  # what the test variant exports already
    assert_runtimes_agree(*exported("test", tmp_path_factory, **overrides), frames=3)


@pytest.mark.slow
def test_onnxruntime_and_torch_agree_for_nano(tmp_path_factory):
    assert_runtimes_agree(*exported("nano", tmp_path_factory))


def test_runtime_metadata_and_warmup(test_export):
    model, path = test_export
    runtime = OnnxRuntime(path, threads=1)
    assert runtime.info.runtime == "onnxruntime" and runtime.info.batch_size is None  # any batch
    assert runtime.config == model.cfg
    assert runtime.warmup(frames=1) > 0


@pytest.mark.slow
def test_a_fixed_batch_export_runs_that_batch_only(tmp_path):
    torch.manual_seed(0)
    model = DriveMamba(DriveMambaConfig.variant("test")).eval()
    path = export_onnx(model, tmp_path / "fixed.onnx", batch_size=2, scan="fused")
    proto = onnx.load(str(path))
    assert {v.type.tensor_type.shape.dim[0].dim_value for v in [*proto.graph.input, *proto.graph.output]} == {2}
    runtime = OnnxRuntime(path, threads=1)
    assert read_metadata(path)["drivemamba.batch_size"] == "2" and runtime.info.batch_size == 2
    assert runtime.warmup(frames=1) > 0
    frame = {name: t.numpy() for name, t in example_frame(model.cfg, 1).items()}
    with pytest.raises(ValueError, match="exported for batch 2"):
        runtime.step(frame, runtime.initial_state(1))


def test_the_batch_axis_check_refuses_a_graph_whose_batch_was_specialised():
    """torch.onnx re-exports with the batch fixed where the model reads it as a Python int;
    ``check_batch_axis`` (run by every export) turns that into an error."""

    class ReadsTheBatch(torch.nn.Module):
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return x.reshape(int(x.shape[0]), -1) * 2

    class KeepsTheBatch(torch.nn.Module):
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return x.reshape(x.shape[0], -1) * 2

    x = torch.zeros(2, 3, 4)
    shapes = ({0: torch.export.Dim("batch")},)
    programs = {
        module: torch.onnx.export(
            module().eval(), (x,), input_names=["x"], dynamo=True, dynamic_shapes=shapes, optimize=False, verbose=False
        )
        for module in (ReadsTheBatch, KeepsTheBatch)
    }
    with pytest.raises(RuntimeError, match=r"batch axis is not 'batch'.*x: 2"):
        check_batch_axis(programs[ReadsTheBatch].model.graph, None)
    check_batch_axis(programs[ReadsTheBatch].model.graph, 2)
    check_batch_axis(programs[KeepsTheBatch].model.graph, None)
    with pytest.raises(RuntimeError, match="batch axis is not 2"):
        check_batch_axis(programs[KeepsTheBatch].model.graph, 2)


def test_weights_past_the_limit_go_to_external_data():
    small = DriveMamba(DriveMambaConfig.variant("test"))
    assert 0 < weight_bytes(small) < EXTERNAL_DATA_BYTES and not needs_external_data(small)
    assert needs_external_data(small, limit=weight_bytes(small) - 1)
    with torch.device("meta"):  # 2.4 GB of float32 weights, none of them allocated
        big = torch.nn.Sequential(torch.nn.Linear(25_000, 24_000), torch.nn.Linear(24_000, 1))
    assert weight_bytes(big) == 4 * (25_000 * 24_000 + 24_000 + 24_000 + 1) > 2**31
    assert needs_external_data(big)
    shared = torch.nn.Linear(10, 10, bias=False)
    assert weight_bytes(torch.nn.Sequential(shared, shared)) == 400  # a shared weight counts once


@pytest.mark.slow
def test_a_cached_export_past_the_limit_keeps_its_weights_beside_the_graph(tmp_path, monkeypatch, test_export_fused):
    """The cache's export of a model over the external-data limit (lowered here): the graph and
    its ``.data`` file in the cache, nothing partial left, and the same answers as the file with
    the weights inside."""
    monkeypatch.setenv("DRIVEMAMBA_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(onnx_export, "EXTERNAL_DATA_BYTES", 100_000)
    model, inside = test_export_fused
    path = cached_export(model, "test-external", scan="fused")
    data = path.with_name(path.name + ".data")
    assert sorted(f.name for f in path.parent.iterdir()) == [path.name, data.name]
    assert data.stat().st_size > 0.9 * weight_bytes(model) > 100_000
    assert read_metadata(path)["drivemamba.batch_size"] == "dynamic"
    assert cached_export(model, "test-external", scan="fused") == path  # the cache's hit
    external, reference = OnnxRuntime(path, threads=1), OnnxRuntime(inside, threads=1)
    frame = moving_frames(model.cfg, 1, batch=2)[0]
    got, _ = external.step(frame, external.initial_state(2))
    expected, _ = reference.step(frame, reference.initial_state(2))
    for name in COMPARED:
        np.testing.assert_array_equal(got[name], expected[name])


def _one_scan_session(softplus: int, layout: int | None = None, reverse: int = 0):
    """An onnxruntime session over one drivemamba::SelectiveScan node, with the package's library
    (``layout`` None: the attribute left out, as in files written before it existed)."""
    import onnxruntime as ort
    from onnx import TensorProto, helper

    from drivemamba.export.fused_scan import DOMAIN, INPUTS, onnxruntime_library

    attributes = {"delta_softplus": softplus} | ({} if layout is None else {"layout": layout})
    attributes |= {"reverse": reverse} if reverse else {}
    node = helper.make_node("SelectiveScan", list(INPUTS), ["out"], domain=DOMAIN, **attributes)
    inputs = [helper.make_tensor_value_info(name, TensorProto.FLOAT, None) for name in INPUTS]
    graph = helper.make_graph([node], "scan", inputs, [helper.make_tensor_value_info("out", TensorProto.FLOAT, None)])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17), helper.make_opsetid(DOMAIN, 1)])
    options = ort.SessionOptions()
    options.register_custom_ops_library(onnxruntime_library(1))
    return ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])


@pytest.mark.parametrize(
    ("layout", "reverse"), [(None, 0), (0, 0), (1, 0), (1, 1)], ids=["no-layout", "layout-0", "rows", "rows-reverse"]
)
@pytest.mark.parametrize(("batch", "n", "length", "softplus"), [(1, 16, 64, 1), (2, 5, 37, 0), (3, 9, 1, 1)])
def test_the_onnxruntime_scan_kernel_matches_the_reference(batch, n, length, softplus, layout, reverse):
    from drivemamba.model.ssm import selective_scan

    g = torch.Generator().manual_seed(batch * 100 + n)
    d = 11  # with the rows layout: one block of 8 channels and a partial one
    feeds = {
        "u": torch.randn(batch, d, length, generator=g),
        "delta": torch.rand(batch, d, length, generator=g) * 2 - (1 if softplus else 0),
        "A": -torch.rand(d, n, generator=g) * 3,
        "B": torch.randn(batch, n, length, generator=g),
        "C": torch.randn(batch, n, length, generator=g),
        "D": torch.randn(d, generator=g),
        "z": torch.randn(batch, d, length, generator=g),
        "delta_bias": torch.randn(d, generator=g) * 0.1,
    }
    session = _one_scan_session(softplus, layout, reverse)
    rows = {k: v.transpose(1, 2).contiguous() if v.dim() == 3 else v for k, v in feeds.items()}
    (out,) = session.run(None, {k: v.numpy() for k, v in (rows if layout == 1 else feeds).items()})
    if reverse:  # the reference over the sequence flipped along L, flipped back
        flipped = {k: v.flip(-1) if v.dim() == 3 else v for k, v in feeds.items()}
        expected = selective_scan(**flipped, delta_softplus=bool(softplus), backend="reference").flip(-1)
    else:
        expected = selective_scan(**feeds, delta_softplus=bool(softplus), backend="reference")
    got = torch.from_numpy(out).transpose(1, 2) if layout == 1 else torch.from_numpy(out)
    torch.testing.assert_close(got, expected, rtol=6e-4, atol=2e-3)


def test_the_onnxruntime_convolution_kernel_matches_conv1d():
    """drivemamba::CausalConv1dSiLU in onnxruntime equals torch's silu(causal Conv1d) on rows,
    and refuses a weight that does not fit."""
    import onnxruntime as ort
    from onnx import TensorProto, helper

    from drivemamba.export.fused_scan import CONV_OP_TYPE, DOMAIN, onnxruntime_library

    names = ("x", "weight", "bias")
    node = helper.make_node(CONV_OP_TYPE, list(names), ["out"], domain=DOMAIN)
    inputs = [helper.make_tensor_value_info(name, TensorProto.FLOAT, None) for name in names]
    graph = helper.make_graph([node], "conv", inputs, [helper.make_tensor_value_info("out", TensorProto.FLOAT, None)])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17), helper.make_opsetid(DOMAIN, 1)])
    options = ort.SessionOptions()
    options.register_custom_ops_library(onnxruntime_library(1))
    session = ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])
    torch.manual_seed(0)
    conv = torch.nn.Conv1d(20, 20, 4, groups=20, padding=3)
    x = torch.randn(2, 33, 20)
    feeds = {"x": x.numpy(), "weight": conv.weight.detach().numpy(), "bias": conv.bias.detach().numpy()}
    (out,) = session.run(None, feeds)
    with torch.no_grad():
        expected = torch.nn.functional.silu(conv(x.transpose(1, 2))[..., :33]).transpose(1, 2)
    torch.testing.assert_close(torch.from_numpy(out), expected, rtol=1e-5, atol=1e-6)
    reverse_node = helper.make_node(CONV_OP_TYPE, list(names), ["out"], domain=DOMAIN, reverse=1)
    graph = helper.make_graph([reverse_node], "conv", inputs, graph.output)
    model = helper.make_model(graph, opset_imports=model.opset_import)
    reverse = ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])
    (out,) = reverse.run(None, feeds)
    with torch.no_grad():
        expected = torch.nn.functional.silu(conv(x.flip(1).transpose(1, 2))[..., :33]).transpose(1, 2).flip(1)
    torch.testing.assert_close(torch.from_numpy(out), expected, rtol=1e-5, atol=1e-6)
    feeds["weight"] = np.zeros((19, 1, 4), np.float32)
    with pytest.raises(ort.capi.onnxruntime_pybind11_state.InvalidArgument, match="weight must be"):
        session.run(None, feeds)


def test_the_onnxruntime_scan_kernel_refuses_mismatched_shapes():
    import onnxruntime as ort

    feeds = {
        "u": np.zeros((1, 4, 10), np.float32),
        "delta": np.zeros((1, 4, 10), np.float32),
        "A": np.zeros((4, 8), np.float32),
        "B": np.zeros((1, 8, 9), np.float32),  # L 9, not 10
        "C": np.zeros((1, 8, 10), np.float32),
        "D": np.zeros(4, np.float32),
        "z": np.zeros((1, 4, 10), np.float32),
        "delta_bias": np.zeros(4, np.float32),
    }
    session = _one_scan_session(0)
    with pytest.raises(ort.capi.onnxruntime_pybind11_state.InvalidArgument, match="shapes do not match"):
        session.run(None, feeds)
    feeds["B"] = np.zeros((1, 8, 10), np.float32)
    feeds["A"] = np.zeros((4, 8, 1), np.float32)  # rank 3
    with pytest.raises(ort.capi.onnxruntime_pybind11_state.InvalidArgument, match="wrong rank"):
        session.run(None, feeds)
    feeds["A"] = np.zeros((4, 8), np.float32)
    session.run(None, feeds)  # mamba's layout fits; the rows layout reads B as [batch, L, N]
    with pytest.raises(ort.capi.onnxruntime_pybind11_state.InvalidArgument, match="shapes do not match"):
        _one_scan_session(0, layout=1).run(None, feeds)
    with pytest.raises(Exception, match="layout must be 0 or 1"):
        _one_scan_session(0, layout=2)
    with pytest.raises(Exception, match="reverse = 1 needs layout = 1"):
        _one_scan_session(0, layout=0, reverse=1)
