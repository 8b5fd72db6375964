"""A live source's frame made ready for the screen's own path (console.live_feed): a frame larger than
any display shows travels downscaled (a 1024x1024 frame at 768x768: 56 % of the bytes through the pipe)."""

from __future__ import annotations

from dataclasses import replace

import cv2

from console.messages import FrameMsg, LiveFrame

SCREEN_MAX_PX = 768  # a plane's longer side on its way to the screen (a 1400x900 window shows ~490 px per plane)


def screen_copy(frame: FrameMsg, max_px: int = SCREEN_MAX_PX) -> LiveFrame:
    """`frame` as a LiveFrame whose images fit in max_px x max_px (the source's own when they already fit)."""
    longest = max((max(image.shape[:2]) for image in frame.images.values()), default=0)
    if longest <= max_px:
        return LiveFrame(frame)
    scale = max_px / float(longest)
    images = {plane: cv2.resize(image, (max(1, round(image.shape[1] * scale)), max(1, round(image.shape[0] * scale))),
                                interpolation=cv2.INTER_AREA)
              for plane, image in frame.images.items()}  # plane -> (h', w') uint8
    return LiveFrame(replace(frame, images=images), image_scale=scale)
