"""Export of the per-frame step to ONNX, and the runtimes (ONNX Runtime, PyTorch) behind one interface."""
