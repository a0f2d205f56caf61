"""DriveMamba: a task-centric Mamba model for end-to-end driving, trained, exported and served.

The package's sub-packages are the repository's top-level folders: ``model`` (the network and
its selective scan), ``export`` (ONNX and the runtimes), ``server`` (REST and gRPC), ``clients``
(Python client, replay, load test), ``data`` (the synthetic world and drive logs), ``train``,
``eval`` and ``bench``.
"""

__version__ = "0.1.0"
