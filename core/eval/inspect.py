"""``python -m core.eval inspect``: what one of our trackers saw and decided, frame by frame.

    python -m core.eval inspect --sequences DIR --sequence Woman --preset full --frames 110:130
    python -m core.eval inspect ... --variant g='{"preset":"full","detect_with":"g"}' --out DIR

Runs the tracker from the first frame with `Tracker.record_diagnostics` on and prints, for the
chosen frames, the IoU with the ground truth, the PSR, the quality (PSR over the target's running
reference), the confidence and state, whether the model learned, whether re-detection moved the
target, and the deep block's share of the fused response. With ``--out`` it also writes one PNG per
frame: the search region with the ground truth (green) and the tracker's box (magenta), the
response map, and each block's spatial weight, saliency mask and attention support. Use it at
the frames ``diverge`` names.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from .metrics import overlaps
from .otb import decode_frames, find_manifest, load_manifest, load_sequence, to_one_based

PANEL = 160  # pixels per map panel
_MAPS = ("response", "hc_weight", "hc_mask", "hc_attention_share", "deep_weight", "deep_mask",
         "deep_attention_share")  # fmt: skip


def parse_frames(text: str | None, length: int) -> range:
    """'A:B' (inclusive, 0-based frame indices) or None for every frame."""
    if not text:
        return range(1, length)
    try:
        lo, hi = (int(part) for part in text.split(":"))
    except ValueError:
        raise ValueError(f"--frames must be A:B (0-based, inclusive), got {text!r}") from None
    if not 1 <= lo <= hi < length:
        raise ValueError(f"--frames {text}: the sequence has frames 1..{length - 1} to inspect")
    return range(lo, hi + 1)


def run_with_diagnostics(config: dict, frames: list[np.ndarray], init_box, last: int):
    """Boxes (0-based) and per-frame diagnostics of frames 0..last (diagnostics[0] is None)."""
    from core import Tracker, TrackerConfig

    tracker = Tracker(TrackerConfig(**config))
    tracker.record_diagnostics = True
    boxes = [tracker.init(frames[0], init_box).box]
    diagnostics: list[dict | None] = [None]
    for frame in frames[1 : last + 1]:
        boxes.append(tracker.update(frame).box)
        diagnostics.append(tracker.diagnostics)
    return np.array(boxes, dtype=np.float64), diagnostics


def table(frames: range, ious: np.ndarray, diagnostics: list[dict | None]) -> str:
    lines = [
        "| frame | IoU | PSR | quality | PSR ref | confidence | state | learned | re-detected | deep share |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for i in frames:
        d = diagnostics[i]
        assert d is not None
        lines.append(
            f"| {i} | {ious[i]:.2f} | {d['psr']:.1f} | {d['quality']:.2f} | {d['psr_ref']:.1f} | "
            f"{d['confidence']:.2f} | {d['state']} | {'yes' if d['learned'] else ''} | "
            f"{'yes' if d['redetected'] else ''} | {d['deep_share']:.2f} |"
        )
    return "\n".join(lines)


def _map_panel(values: np.ndarray, title: str) -> np.ndarray:
    lo, hi = float(values.min()), float(values.max())
    scaled = (
        np.zeros_like(values, dtype=np.uint8)
        if hi <= lo
        else ((values - lo) / (hi - lo) * 255).astype(np.uint8)
    )
    panel = cv2.resize(cv2.applyColorMap(scaled, cv2.COLORMAP_VIRIDIS), (PANEL, PANEL),
                       interpolation=cv2.INTER_NEAREST)  # fmt: skip
    cv2.putText(panel, title, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(panel, f"{lo:.3g}..{hi:.3g}", (3, PANEL - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.3,
                (255, 255, 255), 1, cv2.LINE_AA)  # fmt: skip
    return panel


def _region_panel(frame: np.ndarray, center, side: float, gt_box, box) -> np.ndarray:
    """The search region around `center` (side px) with both boxes, resized to PANEL."""
    image = frame if frame.ndim == 3 else cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
    half = max(side / 2, 8.0)
    y0, x0 = center[0] - half, center[1] - half
    scale = PANEL / (2 * half)
    matrix = np.array([[scale, 0, -x0 * scale], [0, scale, -y0 * scale]], dtype=np.float64)
    region = cv2.warpAffine(
        image, matrix, (PANEL, PANEL), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    for b, colour in ((gt_box, (0, 200, 0)), (box, (255, 0, 255))):
        if b is None or not np.all(np.isfinite(b)):
            continue
        x, y, w, h = b
        p0 = (int(round((x - x0) * scale)), int(round((y - y0) * scale)))
        p1 = (int(round((x + w - x0) * scale)), int(round((y + h - y0) * scale)))
        cv2.rectangle(region, p0, p1, colour, 1)
    return region


def write_panels(
    out: Path, name: str, frames: range, images, gt0, boxes, diagnostics, window_side
) -> list[Path]:
    """One PNG per frame: the region, then every map the diagnostics hold."""
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for i in frames:
        d = diagnostics[i]
        assert d is not None
        tiles = [_region_panel(images[i], d["search_center"], window_side(i), gt0[i], boxes[i])]
        tiles += [_map_panel(np.asarray(d[key], dtype=np.float32), key) for key in _MAPS if key in d]
        strip = np.hstack(tiles)
        caption = (f"{name} frame {i}: psr {d['psr']:.1f} q {d['quality']:.2f} {d['state']}"
                   f"{' learned' if d['learned'] else ''}{' REDETECTED' if d['redetected'] else ''}")  # fmt: skip
        strip = cv2.copyMakeBorder(strip, 18, 0, 0, 0, cv2.BORDER_CONSTANT, value=(0, 0, 0))
        cv2.putText(strip, caption, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
        path = out / f"{name}_{i:05d}.png"
        cv2.imwrite(str(path), strip)
        written.append(path)
    return written


def main(args) -> int:
    import sys

    from .specs import SpecError, specs_from_args

    try:
        specs = specs_from_args(args.preset, args.variant, [])
    except SpecError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if len(specs) != 1:
        print("error: inspect takes exactly one --preset or --variant", file=sys.stderr)
        return 2
    spec = specs[0]
    manifest = load_manifest(Path(args.manifest) if args.manifest else find_manifest(args.sequences))
    try:
        sequence = load_sequence(args.sequences, args.sequence, manifest.get(args.sequence))
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        chosen = parse_frames(args.frames, len(sequence))
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    images = decode_frames(sequence)
    boxes, diagnostics = run_with_diagnostics(spec.config, images, sequence.init_box, chosen[-1])
    gt = sequence.groundtruth[: len(boxes)]
    ious = overlaps(to_one_based(boxes), gt)
    print(f"{spec.name} on {sequence.name}, frames {chosen[0]}..{chosen[-1]}\n")
    print(table(chosen, ious, diagnostics))
    if args.out:
        out = Path(args.out)
        gt0 = gt - np.array([1.0, 1.0, 0.0, 0.0])  # 0-based, as the tracker's boxes

        def window_side(i: int) -> float:
            # the region shown: three target sizes around the search centre, at least 48 px
            b = boxes[i]
            return max(3.0 * float(np.sqrt(max(b[2] * b[3], 1.0))), 48.0)

        paths = write_panels(out, spec.name, chosen, images, gt0, boxes, diagnostics, window_side)
        (out / f"{spec.name}_{sequence.name}.json").write_text(
            json.dumps(
                [
                    {"frame": i, "iou": float(ious[i])}
                    | {k: v for k, v in (diagnostics[i] or {}).items() if not isinstance(v, np.ndarray)}
                    for i in chosen
                ],
                indent=1,
                default=float,
            )
        )
        print(f"\n{len(paths)} panels in {out}")
    return 0
