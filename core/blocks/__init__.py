"""Feature blocks of the tracker: one `FeatureBlock` design, two instances.

`HandCraftedBlock` (fHOG, ColorNames, grey/intensity channels on the BACF grid, every scale) and
`DeepBlock` (CNN features on their own odd grid, centre scale) share grid, label, window, state
arrays, detection and the ASTABSCF training step through `FeatureBlock`.
"""

from core.blocks.base import FeatureBlock
from core.blocks.deep import DeepBlock
from core.blocks.handcrafted import HandCraftedBlock

__all__ = ["DeepBlock", "FeatureBlock", "HandCraftedBlock"]
