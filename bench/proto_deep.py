"""Prototype of the deep block on top of the unchanged Tracker (used before tracker.py could be
edited): DP/AUC and process-CPU FPS over sequences for a few deep settings.

    OMP_NUM_THREADS=1 .venv/bin/python bench/proto_deep.py --preset full --backbone efficientnet_lite0_s8 \
        --layer block4 --cells 25 [--weight 0.5] [--names a,b]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
import types
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_tracker import DEFAULT_SEQUENCES, load, score  # noqa: E402
from core import Tracker, TrackerConfig  # noqa: E402
from core.deep import get_extractor  # noqa: E402
from core.filters.bacf import irfft2  # noqa: E402
from core.filters.deep_block import DeepBlock  # noqa: E402
from core.filters.saliency import saliency_mask  # noqa: E402


class ProtoDeepTracker(Tracker):
    deep_settings: dict = {}

    def _derive(self):
        super()._derive()
        s = self._s
        cfg = types.SimpleNamespace(**self.config.model_dump(), **self.deep_settings)
        self.dcfg = cfg
        ex = get_extractor(cfg.deep_backbone, cfg.deep_threads)
        self.deep = DeepBlock(cfg, ex, s["window_px"], (s["base_h"], s["base_w"]), self.grid)

    def _array_shapes(self):
        return {**super()._array_shapes(), **self.deep.array_shapes()}

    def _deep_x(self, image, first):
        s = self._s
        side = int(round(s["window_px"] * s["scale"]))
        return self.deep.features(image, (s["pos_y"], s["pos_x"]), side, self._a, first)

    def _track(self, image):
        s = self._s
        self._before = (s["pos_y"], s["pos_x"], s["scale"])
        self._xd = self._deep_x(image, False)
        self._rd = self.deep.response_on_hc_grid(self._a, self._xd)
        return super()._track(image)

    def _respond(self, filt, x):
        r_hat = np.einsum("kmn,skmn->smn", filt.conj(), x)
        w = np.float32(self.dcfg.deep_weight)
        r_hat = ((1 - w) * r_hat + w * self._rd[None]).astype(np.complex64)
        return r_hat, irfft2(r_hat, self.grid)

    def _learn(self, image, sample, first):
        super()._learn(image, sample, first)
        s = self._s
        if first:
            xd = self._deep_x(image, True)
        else:
            y0, x0, sc0 = self._before
            xd = self.deep.training_sample(self._xd, s["pos_y"] - y0, s["pos_x"] - x0, sc0)
        mask = None
        if self.config.background_suppression:
            g = self.deep.grid
            gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
            target_px = (s["base_h"] * s["scale"], s["base_w"] * s["scale"])
            mask = saliency_mask(gray, (s["pos_y"], s["pos_x"]), target_px, self.deep.target_cells, g,
                                 self.config.saliency_threshold)
        self.deep.learn(self._a, xd, first, s["age"] + 1, mask)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="full")
    ap.add_argument("--backbone", default="efficientnet_lite0_s8")
    ap.add_argument("--layer", default="block4")
    ap.add_argument("--cells", type=int, default=25)
    ap.add_argument("--channels", type=int, default=0)
    ap.add_argument("--weight", type=float, default=0.5)
    ap.add_argument("--sigma", type=float, default=0.25)
    ap.add_argument("--lr", type=float, default=0.008)
    ap.add_argument("--rate", type=float, default=0.2)
    ap.add_argument("--nodeep", action="store_true")
    ap.add_argument("--names", default="")
    ap.add_argument("--max-frames", type=int, default=100000)
    args = ap.parse_args()
    names = args.names.split(",") if args.names else sorted(p.name for p in DEFAULT_SEQUENCES.iterdir())
    ProtoDeepTracker.deep_settings = dict(
        deep_backbone=args.backbone, deep_layer=args.layer, deep_cells=args.cells, deep_threads=1,
        deep_channels=args.channels or None, deep_weight=args.weight, deep_sigma_factor=args.sigma,
        deep_learning_rate=args.lr, deep_attention_rate=args.rate)
    cls = Tracker if args.nodeep else ProtoDeepTracker
    dps, aucs, cpu, frames, per = [], [], 0.0, 0, []
    for name in names:
        imgs, truth = load(DEFAULT_SEQUENCES / name, args.max_frames)
        t = cls(TrackerConfig(preset=args.preset))
        boxes = [truth[0]]
        c0 = time.process_time()
        t.init(imgs[0], tuple(truth[0]))
        for im in imgs[1:]:
            boxes.append(t.update(im).box)
        cpu += time.process_time() - c0
        frames += len(imgs)
        dp, auc = score(np.array(boxes, dtype=float), truth)
        dps.append(dp); aucs.append(auc); per.append(f"{100*auc:.0f}")
    print(f"{args} DP {100*np.mean(dps):.1f} AUC {100*np.mean(aucs):.1f} cpuFPS {frames/cpu:.1f} per {' '.join(per)}")


if __name__ == "__main__":
    main()
