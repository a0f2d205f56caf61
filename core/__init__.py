"""The torch-free bottom layer: what every other layer of DriveMamba agrees on.

| module | what it owns |
|---|---|
| ``vocabulary.py`` | cameras, classes, commands, CAN bus fields, ranges, step times, ego size |
| ``config.py`` | ``DriveMambaConfig``: every size and switch of the model, and its variants |
| ``contract.py`` | the tensor contract: names, shapes and dtypes of a frame, the state, the outputs |
| ``frame.py`` | the one builder of a frame's arrays |
| ``schemas.py`` | the wire schemas: the JSON the server reads and writes |

Nothing here imports torch, so the client, the replay tool and the load tester stand on it alone.
"""
