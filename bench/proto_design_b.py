"""Design B of ALGORITHM.md §4.3, as a measured alternative to the deep block (design A):
the deep maps, PCA-compressed on frame 1 and power-normalised to the HC block's energy, are
bilinearly resized onto the HC grid and concatenated to the HC channels (one filter, one weight,
one mask, one learning rate). Prototype only (the PCA basis is not in the state).

    OMP_NUM_THREADS=1 .venv/bin/python bench/proto_design_b.py --preset full --channels 16
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import cv2
import numpy as np
from bench_tracker import DEFAULT_SEQUENCES, load, score

from core import Tracker, TrackerConfig
from core.deep import get_extractor
from core.features.patch import sample_patch
from core.filters.bacf import rfft2
from core.filters.deep_block import pca_basis


class DesignB(Tracker):
    channels = 16
    backbone, layer, patch_px = "efficientnet_lite0_s8", "block4", 200

    def _derive(self):
        super()._derive()
        self.K_hc = self.K
        self.K = self.K_hc + self.channels
        self.ex = get_extractor(self.backbone, 1)

    def _features(self, image, scales):
        self.K = self.K_hc
        hc = super()._features(image, scales)
        self.K = self.K_hc + self.channels
        s = self._s
        side = int(round(s["window_px"] * s["scale"]))
        patch = sample_patch(image, (s["pos_y"], s["pos_x"]), (side, side), (self.patch_px, self.patch_px))
        cells = self.ex.extract(patch)[self.layer]
        if not hasattr(self, "basis"):
            self.basis = pca_basis(cells, self.channels)
        cells = cells @ self.basis
        M, N = self.grid.M, self.grid.N
        resized = (
            cv2.resize(cells, (N, M), interpolation=cv2.INTER_LINEAR).reshape(M, N, -1).transpose(2, 0, 1)
        )
        deep = rfft2(resized * self.window).astype(np.complex64)
        # ECO-style per-block normalisation with the HC block as the unit: the deep channels get
        # the HC block's mean energy per channel (Parseval: spectral energy = spatial energy * T)
        hc_per_channel = float(np.sum(np.abs(hc[len(scales) // 2]) ** 2)) / self.K_hc
        deep_total = max(float(np.sum(np.abs(deep) ** 2)), 1e-12)
        deep *= np.float32(np.sqrt(hc_per_channel * self.channels / deep_total))
        return np.concatenate([hc, np.broadcast_to(deep, (len(scales),) + deep.shape)], axis=1)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="full")
    ap.add_argument("--channels", type=int, default=16)
    ap.add_argument("--names", default="")
    args = ap.parse_args()
    DesignB.channels = args.channels
    names = args.names.split(",") if args.names else sorted(p.name for p in DEFAULT_SEQUENCES.iterdir())
    dps, aucs, per, cpu, frames = [], [], [], 0.0, 0
    for name in names:
        images, truth = load(DEFAULT_SEQUENCES / name, 100000)
        tracker = DesignB(TrackerConfig(preset=args.preset))
        boxes = [truth[0]]
        c0 = time.process_time()
        tracker.init(images[0], tuple(truth[0]))
        for image in images[1:]:
            boxes.append(tracker.update(image).box)
        cpu += time.process_time() - c0
        frames += len(images)
        dp, auc = score(np.array(boxes, dtype=float), truth)
        dps.append(dp), aucs.append(auc), per.append(f"{100 * auc:.0f}")
    print(
        f"design B {args.preset} +{args.channels} PCA ch of efficientnet_lite0_s8/block4 @200px: DP {100 * np.mean(dps):.1f} "
        f"AUC {100 * np.mean(aucs):.1f} cpuFPS {frames / cpu:.1f} per {' '.join(per)}"
    )


if __name__ == "__main__":
    main()
