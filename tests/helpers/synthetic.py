"""A clip generated here, with its true boxes: a textured object moving on a smooth path over a
textured background. The tracker tests run on it without any shared data."""

from __future__ import annotations

import math

import cv2
import numpy as np

H, W = 180, 240  # frame height, width in pixels
OBJ = (30, 26)  # object height, width in pixels


def _texture(rng, shape, blur):
    noise = rng.uniform(0, 255, shape).astype(np.float32)
    return cv2.GaussianBlur(noise, (0, 0), blur)


def moving_object_clip(n_frames=40, seed=0, grey=False):
    """(frames, boxes): BGR uint8 frames and the object's 0-based (x, y, w, h) in each."""
    rng = np.random.default_rng(seed)
    background = _texture(rng, (H, W, 3), 3.0)
    background = cv2.normalize(background, None, 40, 200, cv2.NORM_MINMAX)
    obj = _texture(rng, (*OBJ, 3), 1.0)
    obj = cv2.normalize(obj, None, 0, 255, cv2.NORM_MINMAX)
    obj[..., 2] = np.clip(obj[..., 2] + 60, 0, 255)  # reddish, so colour features see it too
    frames, boxes = [], []
    for t in range(n_frames):
        cx = 70 + 90 * t / n_frames + 6 * math.sin(t / 4)
        cy = 80 + 25 * math.sin(t / 7)
        x0, y0 = int(round(cx - OBJ[1] / 2)), int(round(cy - OBJ[0] / 2))
        frame = background.copy()
        frame[y0 : y0 + OBJ[0], x0 : x0 + OBJ[1]] = obj
        frame = np.clip(frame + rng.normal(0, 4, frame.shape), 0, 255).astype(np.uint8)
        if grey:
            frame = cv2.cvtColor(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)
        frames.append(frame)
        boxes.append((float(x0), float(y0), float(OBJ[1]), float(OBJ[0])))
    return frames, boxes


def iou(a, b) -> float:
    """Intersection over union of two (x, y, w, h) boxes."""
    ix = max(0.0, min(a[0] + a[2], b[0] + b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[1] + a[3], b[1] + b[3]) - max(a[1], b[1]))
    inter = ix * iy
    return inter / (a[2] * a[3] + b[2] * b[3] - inter)
