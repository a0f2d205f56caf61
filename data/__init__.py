"""The synthetic world and drive logs in nuScenes format.

- ``world``: highway-env scenes, the expert ego, scripted events, the simulated log.
- ``rig``: the six nuScenes-like cameras (intrinsics, extrinsics, projections).
- ``render``: RGB and ground-truth depth per camera (a numpy ray caster; why, in its docstring).
- ``nuscenes_format``: the folder layout, tokens and conventions of a drive log.
- ``generate``: scenes -> a nuScenes-format folder, deterministic and resumable.
- ``dataset``: a torch Dataset of frames in scene order (ours or real nuScenes) and a
  streaming batch sampler.
- ``show``: a picture of one sample.
- ``commands``: ``drivemamba data generate`` / ``drivemamba data show``.
"""
