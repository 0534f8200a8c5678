"""What a preview image shows (`view`), as linear HDR and as tonemapped 8-bit sRGB.

Views: "lit" the final image (emission + albedo / pi x (probes' + punctual irradiance));
"indirect" the probes' part alone, albedo x E_probes / pi (0 off surfaces); "irradiance"
E_probes itself (0 off surfaces); "probes" the lit image with a sphere per probe shaded by its
own SH; "state" spheres in state colours; "weights" per-volume blend weights as colours. The
last two are debug colours (composited after the tonemap in the PNG, written as linear
values in the HDR image). Files in a bake folder: `preview_file_name`."""

from __future__ import annotations

import numpy as np

from .renderer import PreviewFrame
from .tonemap import auto_exposure, linear_to_srgb, tonemap

VIEWS = ("lit", "indirect", "irradiance", "probes", "state", "weights")
IMAGE_FORMATS = ("png", "exr")
_DEBUG_MODE = {"lit": None, "indirect": None, "irradiance": None, "probes": "probes", "state": "state",
               "weights": "weights"}


def check_view(view: str) -> str:
    """`view` if it is one of VIEWS; else ValueError naming it and the choices."""
    if view not in VIEWS:
        raise ValueError(f"view must be one of {', '.join(VIEWS)}, got {view!r}")
    return view


def debug_mode(view: str) -> str | None:
    """The PreviewRenderer.render `debug` pass that draws `view` (None: the plain lighting pass)."""
    return _DEBUG_MODE[check_view(view)]


def preview_file_name(k: int, view: str = "lit", fmt: str = "png") -> str:
    """A bake folder's file of camera k: preview-K.png / .exr for "lit", else preview-K-VIEW.FMT."""
    if fmt not in IMAGE_FORMATS:
        raise ValueError(f"format must be one of {', '.join(IMAGE_FORMATS)}, got {fmt!r}")
    return f"preview-{int(k)}.{fmt}" if check_view(view) == "lit" else f"preview-{int(k)}-{view}.{fmt}"


def view_radiance(frame: PreviewFrame, view: str) -> np.ndarray:
    """(H, W, 3) float32 linear values of `view` before any debug overlay (the frame must come
    from `debug_mode(view)`)."""
    assert frame.albedo is not None and frame.irradiance is not None  # every PreviewRenderer frame has them
    if view == "indirect":
        return np.where(frame.mask[..., None], frame.albedo * frame.irradiance / np.float32(np.pi),
                        np.float32(0.0)).astype(np.float32)
    if view == "irradiance":
        return np.where(frame.mask[..., None], frame.irradiance, np.float32(0.0)).astype(np.float32)
    return frame.radiance


def view_hdr(frame: PreviewFrame, view: str) -> np.ndarray:
    """(H, W, 3) float32 linear image of `view`: `view_radiance` with the debug overlay's colours
    (linear) where it is drawn."""
    hdr = np.array(view_radiance(frame, check_view(view)), np.float32)
    drawn = frame.overlay[..., 3] > 0.5
    hdr[drawn] = frame.overlay[drawn, :3]
    return hdr


def view_auto_exposure(frame: PreviewFrame, view: str) -> float:
    """Auto exposure of a view: the lit image's for every view but "irradiance", whose own is used
    (irradiance is about pi / albedo brighter than the radiance it makes)."""
    if view == "irradiance":
        return auto_exposure(view_radiance(frame, view), frame.mask)
    return frame.auto_exposure


def compose_image(frame: PreviewFrame, exposure: float, view: str = "lit") -> np.ndarray:
    """(H, W, 3) uint8 sRGB: the tonemapped view with the debug overlay on top."""
    image = tonemap(view_radiance(frame, check_view(view)), exposure)
    drawn = frame.overlay[..., 3] > 0.5
    if drawn.any():
        image[drawn] = np.round(linear_to_srgb(frame.overlay[drawn, :3]) * 255).astype(np.uint8)
    return image
