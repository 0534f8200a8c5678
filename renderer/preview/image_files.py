"""Preview image files: 8-bit sRGB PNG (pillow) and linear float32 RGB OpenEXR (the OpenEXR
package)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_png(path: Path | str, image: np.ndarray) -> Path:
    """Write (H, W, 3) uint8 sRGB as PNG; creates the folder. Returns the path."""
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.ascontiguousarray(image, np.uint8), "RGB").save(path)
    return path


def write_exr(path: Path | str, hdr: np.ndarray) -> Path:
    """Write (H, W, 3) linear RGB as an OpenEXR scanline image of float32 channels R, G, B
    (ZIP compressed, lossless); non-finite values are written as they are. Returns the path."""
    import OpenEXR

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rgb = np.ascontiguousarray(hdr, np.float32)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"an EXR image is (H, W, 3), got {rgb.shape}")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {"RGB": rgb}) as image:
        image.write(str(path))
    return path


def read_exr(path: Path | str) -> np.ndarray:
    """(H, W, 3) float32 RGB of an EXR file written by `write_exr` (or any RGB EXR)."""
    import OpenEXR

    with OpenEXR.File(str(path), separate_channels=False) as image:
        channels = image.channels()
        if "RGB" in channels:
            return np.asarray(channels["RGB"].pixels, np.float32)
        if "RGBA" in channels:
            return np.asarray(channels["RGBA"].pixels[..., :3], np.float32)
        return np.stack([np.asarray(channels[c].pixels, np.float32) for c in "RGB"], axis=-1)
