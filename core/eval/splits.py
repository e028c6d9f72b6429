"""Fixed groupings of sequences for paired comparisons: dataset groups and the two-way split.

Both are defined from names and manifest datasets only, never from results, so no comparison can
choose the grouping that flatters it.

* **Dataset group**: ``OTB-style`` (OTB-2013/2015, TB-50/100), ``aerial`` (UAV123 and
  UAV123@10fps, DTB70, UAVDT, VisDrone: drone video, small targets, camera motion), ``other``
  (VOT, GOT-10k, ...), ``unknown`` (no dataset recorded).
* **Two-way split**: the compared sequences, ordered by group (in the order above) and by name
  (case-insensitively) within a group, are dealt alternately into half 1 and half 2. Each half
  therefore holds about half of every group, and the halves differ by at most one sequence.
  The split is formed over the sequences being compared; on the 26 dev sequences it is fixed.
"""

from __future__ import annotations

OTB_STYLE, AERIAL, OTHER, UNKNOWN = "OTB-style", "aerial", "other", "unknown"
GROUPS = (OTB_STYLE, AERIAL, OTHER, UNKNOWN)
_OTB_PREFIXES = ("OTB", "TB-", "TB50", "TB100", "CVPR13")
_AERIAL_PREFIXES = ("UAV123", "DTB70", "UAVDT", "VISDRONE")


def dataset_group(dataset: str | None) -> str:
    """The group of a manifest ``dataset`` value (e.g. "UAV123@10fps" -> "aerial")."""
    if not dataset:
        return UNKNOWN
    name = dataset.strip().upper()
    if name.startswith(_OTB_PREFIXES):
        return OTB_STYLE
    if name.startswith(_AERIAL_PREFIXES):
        return AERIAL
    return OTHER


def two_way_split(groups: dict[str, str]) -> dict[str, int]:
    """Half (1 or 2) of every sequence, given each sequence's dataset group."""
    ordered = sorted(groups, key=lambda name: (GROUPS.index(groups[name]), name.lower(), name))
    return {name: 1 + index % 2 for index, name in enumerate(ordered)}
