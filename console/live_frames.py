"""A live source's frame made ready for the screen's own path (console.live_feed): a frame larger than the
browsers show it travels downscaled, to the plane size the largest canvas shows (console.live_feed publishes
it in a shared value; a 1024x1024 pair in a 1400x900 window travels at 497x497: a quarter of the bytes through
the pipe, and the console draws it without resizing again)."""

from __future__ import annotations

from dataclasses import replace

from console.messages import FrameMsg, LiveFrame
from console.overlay import fast_downscale

SCREEN_MAX_PX = 768  # a plane's longer side on its way to the screen until a browser says what it shows
SCREEN_MIN_PX = 128  # never smaller, whatever a tiny canvas asks


def screen_px(shared) -> int:
    """The size live frames travel at: the shared value (RawValue "i") within its bounds; SCREEN_MAX_PX without one."""
    value = SCREEN_MAX_PX if shared is None else int(shared.value)
    return max(SCREEN_MIN_PX, value)


def screen_copy(frame: FrameMsg, max_px: int = SCREEN_MAX_PX) -> LiveFrame:
    """`frame` as a LiveFrame whose images fit in max_px x max_px (the source's own when they already fit)."""
    longest = max((max(image.shape[:2]) for image in frame.images.values()), default=0)
    if longest <= max_px:
        return LiveFrame(frame)
    scale = max_px / float(longest)
    images = {plane: fast_downscale(image, (max(1, round(image.shape[1] * scale)), max(1, round(image.shape[0] * scale))))
              for plane, image in frame.images.items()}  # plane -> (h', w') uint8
    return LiveFrame(replace(frame, images=images), image_scale=scale)
