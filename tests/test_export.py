"""Export to ONNX and the two runtimes: a real onnxruntime session against the PyTorch model."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch

from drivemamba.export.onnx_export import export_onnx, graph_input_names, graph_output_names, read_metadata
from drivemamba.export.runtime import OnnxRuntime, TorchRuntime
from drivemamba.model.config import DriveMambaConfig
from drivemamba.model.drivemamba import DriveMamba, example_frame

# Agreement of onnxruntime and torch over 5 streamed frames: float32 kernels differ in summation
# order (convolutions, matmuls, the chunked against the native scan), and the memory carries the
# differences from frame to frame.
RTOL, ATOL = 1e-3, 1e-3
COMPARED = ("boxes", "agent_logits", "motion", "map_points", "map_logits", "plan", "plan_commanded", "depth")


def exported(variant: str, tmp_path_factory, scan: str = "plain") -> tuple[DriveMamba, str]:
    torch.manual_seed(0)
    model = DriveMamba(DriveMambaConfig.variant(variant)).eval()
    path = tmp_path_factory.mktemp("onnx") / f"{variant}-{scan}.onnx"
    return model, str(export_onnx(model, path, model_name=f"{variant}-test", scan=scan))


@pytest.fixture(scope="module")
def test_export(tmp_path_factory):
    return exported("test", tmp_path_factory)


@pytest.fixture(scope="module")
def test_export_fused(tmp_path_factory):
    return exported("test", tmp_path_factory, scan="fused")


def moving_frames(cfg, n):
    frames = []
    for k in range(n):
        f = {name: t.numpy() for name, t in example_frame(cfg, 1, seed=k).items()}
        if k:
            f["ego_to_global"] = frames[0]["ego_to_global"].copy()
            f["ego_to_global"][:, :3, 3] += 4.0 * k * f["ego_to_global"][:, :3, 0]
        frames.append(f)
    return frames


def assert_runtimes_agree(model: DriveMamba, path: str, frames: int = 5) -> None:
    onnx_rt, torch_rt = OnnxRuntime(path, threads=2), TorchRuntime(model)
    s_onnx, s_torch = onnx_rt.initial_state(1), torch_rt.initial_state(1)
    for k, frame in enumerate(moving_frames(model.cfg, frames)):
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
    assert DriveMambaConfig.from_dict(__import__("json").loads(meta["drivemamba.config"])) == model.cfg


def test_onnxruntime_and_torch_agree_over_five_streamed_frames(test_export):
    assert_runtimes_agree(*test_export)


def test_the_fused_scan_is_one_node_per_scan_and_agrees_with_torch(test_export_fused):
    model, path = test_export_fused
    proto = onnx.load(path)
    scans = [n for n in proto.graph.node if n.op_type == "SelectiveScan"]
    cfg = model.cfg
    layers = sum(x for x in (cfg.use_vcl, cfg.use_ltf, cfg.use_trm))
    assert len(scans) == 2 * layers * cfg.num_layers  # two directions per B-Mamba layer
    assert {n.domain for n in scans} == {"ai.onnx.contrib"}
    assert read_metadata(path)["drivemamba.scan"] == "fused"
    assert_runtimes_agree(model, path)


@pytest.mark.slow
def test_onnxruntime_and_torch_agree_for_nano(tmp_path_factory):
    assert_runtimes_agree(*exported("nano", tmp_path_factory))


def test_runtime_metadata_and_warmup(test_export):
    model, path = test_export
    runtime = OnnxRuntime(path, threads=1)
    assert runtime.info.runtime == "onnxruntime" and runtime.info.batch_size == 1
    assert runtime.config == model.cfg
    assert runtime.warmup(frames=1) > 0
