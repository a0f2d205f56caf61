"""Image decoding: camera JPEGs and PNGs into the model's uint8 [cameras, 3, H, W] array.

The format is sniffed from the bytes (not from the part's content type); JPEG goes to
simplejpeg (libjpeg-turbo, strict: a truncated or damaged file is an error, not a grey patch),
PNG to OpenCV. Both sizes are read from the header before anything is decoded, so a wrong-size
or oversized image costs nothing.

Measured with ``python -m drivemamba.server.bench_decode`` on this busy 2-core machine (six
cameras, noisy gradient images, median ms per frame):

| size | JPEG: Pillow | simplejpeg | OpenCV | PNG: Pillow | OpenCV |
|---|---|---|---|---|---|
| 160 x 64 | 1.70 | 0.81 | 0.86 | 2.10 | 1.45 |
| 352 x 128 | 4.69 | 3.38 | 3.49 | 6.53 | 5.59 |
| 704 x 256 | 15.8 | 13.2 | 13.7 | 23.0 | 21.2 |
| 1600 x 900 | 131 | 105 | 110 | 190 | 176 |

Errors: not JPEG or PNG -> 415; undecodable, or not the model's size -> 422.
"""

from __future__ import annotations

import struct

import cv2
import numpy as np
import simplejpeg

from drivemamba.engine import errors

JPEG_MAGIC = b"\xff\xd8\xff"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def sniff(data: bytes) -> str | None:
    """ "jpeg", "png" or None."""
    if data.startswith(JPEG_MAGIC):
        return "jpeg"
    if data.startswith(PNG_MAGIC):
        return "png"
    return None


def image_size(data: bytes, camera: str) -> tuple[int, int]:
    """(width, height) from the header, without decoding."""
    kind = sniff(data)
    if kind is None:
        raise errors.unsupported_media(f"camera {camera}: the image is neither JPEG nor PNG")
    try:
        if kind == "jpeg":
            height, width, _, _ = simplejpeg.decode_jpeg_header(data)
            return int(width), int(height)
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise ValueError("no IHDR chunk")
        width, height = struct.unpack(">II", data[16:24])
        return int(width), int(height)
    except ValueError as error:
        message = f"camera {camera}: corrupt {kind.upper()} header ({error})"
        raise errors.invalid(message, code="corrupt_image") from None


def decode_into(data: bytes, out: np.ndarray, camera: str) -> None:
    """Decode one image into ``out`` (uint8 [3, H, W]), which fixes the size it must have."""
    height, width = out.shape[1:]
    size = image_size(data, camera)
    if size != (width, height):
        raise errors.invalid(
            f"camera {camera}: the image is {size[0]} x {size[1]}, the model takes {width} x {height} "
            "(resize it and scale the intrinsics to match)",
            code="image_size",
        )
    kind = sniff(data)
    try:
        if kind == "jpeg":
            rgb = simplejpeg.decode_jpeg(data, colorspace="RGB", strict=True)
        else:
            bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            if bgr is None:
                raise ValueError("OpenCV could not decode it")
            rgb = bgr[..., ::-1]
    except ValueError as error:
        raise errors.invalid(f"camera {camera}: corrupt {kind.upper()} ({error})", code="corrupt_image") from None
    if rgb.shape != (height, width, 3):
        raise errors.invalid(f"camera {camera}: decoded to {rgb.shape}, expected {(height, width, 3)}", "corrupt_image")
    out[:] = rgb.transpose(2, 0, 1)


def decode_cameras(parts: dict[str, bytes], cameras: tuple[str, ...], height: int, width: int) -> np.ndarray:
    """All cameras' images, in the model's camera order, as uint8 [cameras, 3, H, W]."""
    images = np.empty((len(cameras), 3, height, width), dtype=np.uint8)
    for index, camera in enumerate(cameras):
        decode_into(parts[camera], images[index], camera)
    return images
