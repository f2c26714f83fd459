"""Words both halves of the runtime share: the fingers and the pose type.

The hand (`handd.hand`) drives them and the operator tools (`handd.ops`) show and parse them; keeping the
names here lets each import them without importing the other.
"""

from __future__ import annotations

FINGERS = ("thumb", "index", "middle", "ring", "little")
"""The hand's fingers in pose order (DESIGN.md: thumb, index, middle, ring, little)."""

RELAXED: tuple[float, ...] = (0.0,) * len(FINGERS)
"""Every finger at full relaxation (0 = relaxed, 1 = full contraction)."""

Pose5 = tuple[float, float, float, float, float]
