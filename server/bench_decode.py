"""The image decoders side by side: ``python -m drivemamba.server.bench_decode``.

Decodes six camera images (a smooth gradient with sensor noise, like a camera frame) with
Pillow, simplejpeg and OpenCV, JPEG (quality 90) and PNG, at the variants' sizes, and prints
the median milliseconds per frame of six cameras and the ratios to Pillow, measured in one run.
``server/decode.py`` uses the fastest that the measurement picked.
"""

from __future__ import annotations

import argparse
import io
import time
from collections.abc import Callable

import cv2
import numpy as np
import simplejpeg

SIZES = ((160, 64), (352, 128), (704, 256), (1600, 900))
CAMERAS = 6


def camera_image(height: int, width: int, seed: int = 0) -> np.ndarray:
    y, x = np.mgrid[0:height, 0:width]
    image = np.stack([x * 255 / width, y * 255 / height, ((x + y) % 64) * 4], -1)
    image = image + np.random.default_rng(seed).normal(0, 8, image.shape)
    return np.clip(image, 0, 255).astype(np.uint8)


def median_ms(decode: Callable[[], object], repeats: int) -> float:
    decode()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(CAMERAS):
            decode()
        times.append(time.perf_counter() - start)
    return float(np.median(times) * 1000)


def main() -> None:
    from PIL import Image

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    args = parser.parse_args()
    print("| size | format | Pillow ms | simplejpeg ms | OpenCV ms | simplejpeg / Pillow | OpenCV / Pillow |")
    print("|---|---|---|---|---|---|---|")
    for width, height in SIZES:
        image = camera_image(height, width)
        jpeg = simplejpeg.encode_jpeg(image, quality=90)
        png = cv2.imencode(".png", image[..., ::-1].copy())[1].tobytes()
        repeats = max(3, args.repeats * 352 * 128 // (width * height))
        for name, data in (("JPEG", jpeg), ("PNG", png)):
            pillow = median_ms(lambda data=data: np.asarray(Image.open(io.BytesIO(data)).convert("RGB")), repeats)
            opencv = median_ms(
                lambda data=data: cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), 1), cv2.COLOR_BGR2RGB),
                repeats,
            )
            turbo = 0.0
            if name == "JPEG":
                turbo = median_ms(lambda data=data: simplejpeg.decode_jpeg(data, colorspace="RGB"), repeats)
            cells = [f"{width} x {height}", name, f"{pillow:.2f}", f"{turbo:.2f}" if turbo else "-", f"{opencv:.2f}"]
            cells += [f"{turbo / pillow:.2f}" if turbo else "-", f"{opencv / pillow:.2f}"]
            print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
