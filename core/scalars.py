"""The scalar part of the tracker state: the geometry fixed at (re)init and the per-frame motion.

`TrackerScalars` is written into the state header field by field (its declaration order is the
header's key order) and read back with every type and range checked before any of it sizes an
array. `initial_scalars` is the BACF geometry of ALGORITHM.md §1.2, computed once per target.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

from core.config import TrackerConfig
from core.errors import StateFormatError
from core.result import TrackState

MAX_GRID = 512  # a state naming a bigger grid is refused before it allocates anything
MAX_CELL = 8  # TrackerConfig's bound on cell_size
MAX_FRAME_SIDE = 1 << 16


@dataclass
class TrackerScalars:
    # geometry, fixed at (re)init
    frame_h: int
    frame_w: int
    grey: bool  # the video is grey: intensity channels instead of ColorNames
    cell: int  # HC cell size in pixels
    window_px: int  # side of the square search window at scale 1 (= M * cell)
    M: int  # HC grid rows
    N: int  # HC grid columns
    crop_h: int  # filter support (the crop P) in HC cells
    crop_w: int
    base_h: float  # target size at scale 1
    base_w: float
    scale_min: float
    scale_max: float
    # motion and state, updated every frame
    pos_y: float  # target centre, 0-based pixels
    pos_x: float
    scale: float
    init_scale: float  # the scale at (re)init; results report scale / init_scale
    age: int  # frames since (re)init
    frames_since_confident: int
    non_tracking_run: int  # consecutive frames not in state tracking (the state machine)
    state: TrackState
    psr_ref: float  # running PSR of the frames the model learned on (0: none yet)
    anchor_y: float  # centre at the last frame in state tracking (re-detection searches around it)
    anchor_x: float

    def to_header(self) -> dict:
        out = asdict(self)
        out["state"] = str(self.state)
        return out

    @classmethod
    def from_header(cls, values) -> TrackerScalars:
        """Read and check the header's scalars (StateFormatError on anything wrong)."""
        if not isinstance(values, dict):
            raise StateFormatError("state header has no scalars")
        checked = {}
        for field in fields(cls):
            if field.name not in values:
                raise StateFormatError(f"state header is incomplete: no scalar {field.name!r}")
            checked[field.name] = _checked(field.name, str(field.type), values[field.name])
        scalars = cls(**checked)
        scalars._check_geometry()
        return scalars

    def _check_geometry(self) -> None:
        if not (
            2 <= self.M <= MAX_GRID
            and 2 <= self.N <= MAX_GRID
            and 1 <= self.crop_h <= self.M
            and 1 <= self.crop_w <= self.N
            and self.cell >= 1
            and self.window_px == self.M * self.cell
            and min(self.frame_h, self.frame_w) >= 1
        ):
            raise StateFormatError("state geometry is inconsistent")
        sizes = (self.base_h, self.base_w, self.scale, self.init_scale, self.scale_min, self.scale_max)
        if min(sizes) <= 0:
            raise StateFormatError("state sizes and scales must be positive")
        # Ranges every state this code writes keeps (positions are clamped to the frame after
        # the first frame, a box is no larger than its frame, the scale stays in its limits):
        # outside them a restored tracker would index out of the frame or sample a window of
        # gigabytes, so the state is refused instead.
        h, w = self.frame_h, self.frame_w
        top = max(self.scale, self.init_scale, self.scale_max)
        if not (
            max(h, w) <= MAX_FRAME_SIDE
            and self.cell <= MAX_CELL
            and all(-w <= x <= 2 * w for x in (self.pos_x, self.anchor_x))
            and all(-h <= y <= 2 * h for y in (self.pos_y, self.anchor_y))
            and self.base_h * top <= 2 * h + 2
            and self.base_w * top <= 2 * w + 2
            and self.window_px * top <= 12 * max(h, w) + 64  # search_area_scale <= 10
        ):
            raise StateFormatError("state position, size or scale is out of its range")


def _checked(name: str, kind: str, value):
    """One scalar of the declared kind (the annotations are strings under `from __future__`)."""
    if kind == "int":
        if not isinstance(value, int) or isinstance(value, bool) or value < 0:
            raise StateFormatError(f"state scalar {name!r} must be a non-negative integer")
        return value
    if kind == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise StateFormatError(f"state scalar {name!r} must be a finite number")
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            raise StateFormatError(f"state scalar {name!r} must be true or false")
        return value
    if kind == "TrackState":
        try:
            return TrackState(value)
        except ValueError:
            raise StateFormatError(f"state scalar {name!r} is not a tracker state: {value!r:.40}") from None
    raise AssertionError(f"no check for scalars of type {kind}")


def initial_scalars(frame_hw, box, config: TrackerConfig, grey: bool, state: TrackState) -> TrackerScalars:
    """§1.2: cell size, grid, crop and scale limits for a target `box` (x, y, w, h) in the frame."""
    x, y, w, h = box
    cfg = config
    # smaller cells for small targets, then cap the grid at filter_max_area cells
    cell = cfg.cell_size
    sa = cfg.search_area_scale
    area_cells = (h / cell * sa) * (w / cell * sa)
    if area_cells < cfg.cell_selection_thresh * cfg.filter_max_area:
        cell = min(
            cfg.cell_size,
            max(1, math.ceil(math.sqrt(h * w * sa * sa / (cfg.cell_selection_thresh * cfg.filter_max_area)))),
        )
        area_cells = (h / cell * sa) * (w / cell * sa)
    s0 = math.sqrt(area_cells / cfg.filter_max_area) if area_cells > cfg.filter_max_area else 1.0
    base_h, base_w = h / s0, w / s0
    M = max(int(round(math.sqrt(base_h * sa * base_w * sa) / cell)), 2)
    if cfg.fast_fft_grid:
        M = nearest_fast_size(M)
    window_px = M * cell
    N = M
    crop_h = min(max(int(base_h // cell), 1), M)
    crop_w = min(max(int(base_w // cell), 1), N)
    step = cfg.scale_step
    frame_h, frame_w = frame_hw
    if step > 1.0:
        scale_min = step ** math.ceil(math.log(5.0 / window_px) / math.log(step))
        scale_max = step ** math.floor(math.log(min(frame_h / base_h, frame_w / base_w)) / math.log(step))
    else:
        scale_min = scale_max = 1.0
    return TrackerScalars(
        frame_h=int(frame_h),
        frame_w=int(frame_w),
        grey=grey,
        cell=int(cell),
        window_px=int(window_px),
        M=int(M),
        N=int(N),
        crop_h=crop_h,
        crop_w=crop_w,
        base_h=float(base_h),
        base_w=float(base_w),
        scale_min=float(scale_min),
        scale_max=float(max(scale_max, scale_min)),
        pos_y=float(y + h / 2),
        pos_x=float(x + w / 2),
        scale=float(s0),
        init_scale=float(s0),
        age=0,
        frames_since_confident=0,
        non_tracking_run=0,
        state=state,
        psr_ref=0.0,
        anchor_y=float(y + h / 2),
        anchor_x=float(x + w / 2),
    )


def nearest_fast_size(n: int) -> int:
    """The grid size closest to n whose prime factors are all <= 7 (ties: the larger one).

    pocketfft is several times slower on sizes with large prime factors (47x47: 2.4 ms for 42
    channels against 0.36 ms at 48x48), so the grid moves by at most a cell or two.
    """

    def smooth(m: int) -> bool:
        for p in (2, 3, 5, 7):
            while m % p == 0:
                m //= p
        return m == 1

    for distance in range(n):
        for candidate in (n + distance, n - distance):
            if candidate >= 2 and smooth(candidate):
                return candidate
    return n
