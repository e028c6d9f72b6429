"""Synthetic clips for tracker tests: a textured object on a textured background, with the
events a test needs (a path, an occluder, the object vanishing, or jumping far away). They need
no shared data.

Each frame is BGR uint8 with a little sensor noise; boxes are 0-based (x, y, w, h) or None for
frames where the object is not visible. `moving_object_clip` is the standard clip: the object on
a smooth path across the frame.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

Box = tuple[float, float, float, float]
H, W = 180, 240  # the default scene's frame height and width


def texture(rng: np.random.Generator, shape, blur: float) -> np.ndarray:
    noise = rng.uniform(0, 255, shape).astype(np.float32)
    return cv2.GaussianBlur(noise, (0, 0), blur)


class Scene:
    """A background of `size` (h, w) and one object of `obj` (h, w) pixels."""

    def __init__(self, size=(H, W), obj=(30, 26), seed=0):
        self.rng = np.random.default_rng(seed)
        self.size, self.obj = size, obj
        background = texture(self.rng, (*size, 3), 3.0)
        self.background = cv2.normalize(background, None, 40, 200, cv2.NORM_MINMAX)
        patch = cv2.normalize(texture(self.rng, (*obj, 3), 1.0), None, 0, 255, cv2.NORM_MINMAX)
        patch[..., 2] = np.clip(patch[..., 2] + 60, 0, 255)  # reddish, so colour features see it too
        self.patch = patch

    def frame(self, center: tuple[float, float] | None, occluder: tuple[int, int, int, int] | None = None):
        """One frame with the object centred at `center` (x, y) or absent (None); `occluder` is a
        flat grey rectangle (x, y, w, h) drawn over everything. Returns (frame, box or None)."""
        frame = self.background.copy()
        box = None
        if center is not None:
            oh, ow = self.obj
            x0, y0 = int(round(center[0] - ow / 2)), int(round(center[1] - oh / 2))
            frame[y0 : y0 + oh, x0 : x0 + ow] = self.patch
            box = (float(x0), float(y0), float(ow), float(oh))
        if occluder is not None:
            x, y, w, h = occluder
            frame[y : y + h, x : x + w] = 128.0
        frame = np.clip(frame + self.rng.normal(0, 4, frame.shape), 0, 255).astype(np.uint8)
        return frame, box


def moving_object_clip(n_frames=40, seed=0, grey=False) -> tuple[list[np.ndarray], list[Box]]:
    """(frames, boxes): the object (30x26 px) on a smooth path over a 180x240 background."""
    scene = Scene(seed=seed)
    frames, boxes = [], []
    for t in range(n_frames):
        center = (70 + 90 * t / n_frames + 6 * math.sin(t / 4), 80 + 25 * math.sin(t / 7))
        frame, box = scene.frame(center)
        if grey:
            frame = cv2.cvtColor(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)
        frames.append(frame)
        boxes.append(box)
    return frames, boxes


def iou(a: Box, b: Box) -> float:
    """Intersection over union of two (x, y, w, h) boxes."""
    ix = max(0.0, min(a[0] + a[2], b[0] + b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[1] + a[3], b[1] + b[3]) - max(a[1], b[1]))
    inter = ix * iy
    return inter / (a[2] * a[3] + b[2] * b[3] - inter)
