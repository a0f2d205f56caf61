"""The DriveMamba network: the selective scan and its backends (``ssm``), the bidirectional Mamba
layer (``bimamba``), the scan orders, tokens, memory, heads and the model itself (``drivemamba``),
with its input/output contract (``contract``) and variants (``config``)."""

from drivemamba.core.config import DriveMambaConfig
from drivemamba.model.bimamba import BiMamba, BiMambaBlock
from drivemamba.model.drivemamba import DriveMamba, example_frame
from drivemamba.model.ssm import available_backends, selective_scan

__all__ = [
    "BiMamba",
    "BiMambaBlock",
    "DriveMamba",
    "DriveMambaConfig",
    "available_backends",
    "example_frame",
    "selective_scan",
]
