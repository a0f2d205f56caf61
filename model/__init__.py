"""The DriveMamba network: the selective scan, the bidirectional Mamba layer, and (to come) the
tokens, scan orders, unified decoder, memory and heads."""

from drivemamba.model.bimamba import BiMamba, BiMambaBlock
from drivemamba.model.ssm import available_backends, selective_scan

__all__ = ["BiMamba", "BiMambaBlock", "available_backends", "selective_scan"]
