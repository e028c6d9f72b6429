"""A one-dimensional scale filter (DSST: Danelljan et al., BMVC 2014 / TPAMI 2017), the cheap way
to estimate scale: the translation filter then searches one window instead of five.

Around the target, `S` patches of the target size times `step ** (i - (S-1)/2)` are resampled to
one small template size and described by fHOG; each patch becomes one column of a (D, S) sample,
windowed along the scale axis. A correlation filter over the scale axis, learned in closed form
per feature dimension with a shared denominator (DSST's `A / (B + λ)`), gives a response over the
S scales whose peak is the scale change. Learning interpolates numerator and denominator.
Everything persistent is two arrays the tracker keeps in its state (`scale_num`, `scale_den`).
"""

from __future__ import annotations

import math

import numpy as np

from core.features.hog import fhog
from core.features.patch import sample_patches

MODEL_MAX_AREA = 512  # pixels of the resampled template (fDSST: 32 x 16)
MODEL_MIN_SIDE = 8
HOG_CELL = 4
LAMBDA = 0.01


class ScaleFilter:
    """The scale filter of one target: its template size, scale factors, label and window."""

    def __init__(self, base_hw: tuple[float, float], scales: int, step: float, learning_rate: float):
        self.scales = scales
        self.step = step
        self.factors = step ** (np.arange(scales, dtype=np.float64) - (scales - 1) / 2)
        h, w = base_hw
        shrink = min(1.0, math.sqrt(MODEL_MAX_AREA / max(h * w, 1.0)))
        self.model_hw = (
            max(int(math.floor(h * shrink)), MODEL_MIN_SIDE),
            max(int(math.floor(w * shrink)), MODEL_MIN_SIDE),
        )
        self.base_hw = base_hw
        self.learning_rate = learning_rate
        # label over the scale index, centred (index (S-1)/2 = no change), as DSST's sigma 1/4
        sigma = math.sqrt(scales) * 0.25
        offsets = np.arange(scales) - (scales - 1) / 2
        self.label_hat = np.fft.fft(np.exp(-0.5 * offsets**2 / sigma**2)).astype(np.complex64)
        self.window = np.hanning(scales + 2)[1:-1].astype(np.float32)  # no exact zeros
        cells = (self.model_hw[0] // HOG_CELL) * (self.model_hw[1] // HOG_CELL)
        self.dims = cells * 31

    def sample(self, image: np.ndarray, center_yx, scale: float) -> np.ndarray:
        """(D, S) windowed features of the S scaled patches around `center_yx`, FFT over S."""
        out = np.empty((self.dims, self.scales), dtype=np.float32)
        h, w = self.base_hw
        sides = [(max(int(round(h * scale * f)), 1), max(int(round(w * scale * f)), 1)) for f in self.factors]
        for i, patch in enumerate(sample_patches(image, center_yx, sides, self.model_hw)):  # one shared read
            out[:, i] = fhog(patch, HOG_CELL).ravel() * self.window[i]
        return np.fft.fft(out, axis=1).astype(np.complex64)

    def learn(self, arrays: dict, sample_hat: np.ndarray, first: bool) -> None:
        num = self.label_hat[None, :].conj() * sample_hat
        den = np.einsum("ds,ds->s", sample_hat.real, sample_hat.real) + np.einsum(
            "ds,ds->s", sample_hat.imag, sample_hat.imag
        )
        if first:
            arrays["scale_num"], arrays["scale_den"] = num.astype(np.complex64), den.astype(np.float32)
            return
        eta = np.float32(self.learning_rate)
        arrays["scale_num"] = ((1 - eta) * arrays["scale_num"] + eta * num).astype(np.complex64)
        arrays["scale_den"] = ((1 - eta) * arrays["scale_den"] + eta * den).astype(np.float32)

    def detect(self, arrays: dict, sample_hat: np.ndarray) -> float:
        """The scale change at the response's peak, as an offset in scale steps, refined between
        the sampled scales by a parabola through the peak and its neighbours (the steps are 2 %,
        a frame's change is less): the change is step ** offset."""
        response = np.fft.ifft(
            np.einsum("ds,ds->s", arrays["scale_num"].conj(), sample_hat) / (arrays["scale_den"] + LAMBDA)
        ).real
        i = int(np.argmax(response))
        offset = 0.0
        if 0 < i < self.scales - 1:
            left, mid, right = response[i - 1], response[i], response[i + 1]
            curvature = left - 2 * mid + right
            if curvature < 0:
                offset = float(np.clip(0.5 * (left - right) / curvature, -0.5, 0.5))
        return float(i - (self.scales - 1) / 2 + offset)

    def shifted(self, sample_hat: np.ndarray, steps: float) -> np.ndarray:
        """The sample re-centred `steps` scale steps away, by a Fourier shift along the scale axis:
        the training sample at the new scale without sampling the patches again."""
        k = np.fft.fftfreq(self.scales) * self.scales
        return (sample_hat * np.exp(2j * np.pi * k * steps / self.scales).astype(np.complex64)).astype(
            np.complex64
        )

    def array_shapes(self) -> dict:
        return {
            "scale_num": (np.dtype(np.complex64), (self.dims, self.scales)),
            "scale_den": (np.dtype(np.float32), (self.scales,)),
        }
