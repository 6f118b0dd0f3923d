"""Left and right frames paired by their stamps, not by their order.

Two cameras that are not hardware-triggered, or two topics of a bag, each drop
frames of their own. Pairing by order then shifts every later pair by a
frame; pairing by stamp (ROS's approximate-time policy, for two streams)
keeps the frames whose partner exists and drops, and counts, the others.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np

#: (stamp seconds, image) as a camera or a bag topic delivers them, in time order
Stamped = tuple[float, np.ndarray]


@dataclass
class PairingStats:
    pairs: int = 0
    unpaired_left: int = 0  # frames with no right frame within the window
    unpaired_right: int = 0
    out_of_order: int = 0  # pairs whose time did not advance past the previous pair's

    def summary(self) -> str:
        return (f"{self.pairs} pairs; dropped {self.unpaired_left} left and {self.unpaired_right} right frames "
                f"without a partner within the window" + (f", {self.out_of_order} out of order"
                                                          if self.out_of_order else ""))


def pair_by_stamp(left: Iterable[Stamped], right: Iterable[Stamped], window: float,
                  stats: PairingStats | None = None) -> Iterator[tuple[float, np.ndarray, np.ndarray, float, float]]:
    """Yield ``(t, left, right, t_left, t_right)`` for frames whose stamps differ by at most ``window``.

    Both streams are in time order, so a frame older than the other stream's
    current frame by more than ``window`` can never be paired: it is dropped.
    With ``window`` half a frame period, at most one frame of the other
    stream can be inside it. The pair's time ``t`` is the mean of the two
    stamps (the same as either for triggered cameras); a pair whose time
    does not advance is dropped, since the tracker takes a frame that goes
    back in time as a restart.
    """
    stats = stats if stats is not None else PairingStats()
    lefts, rights = iter(left), iter(right)
    current_left, current_right = next(lefts, None), next(rights, None)
    last_t = -np.inf
    while current_left is not None and current_right is not None:
        t_left, t_right = current_left[0], current_right[0]
        if abs(t_left - t_right) <= window:
            t = 0.5 * (t_left + t_right)
            if t > last_t:
                stats.pairs += 1
                last_t = t
                yield t, current_left[1], current_right[1], t_left, t_right
            else:
                stats.out_of_order += 1
            current_left, current_right = next(lefts, None), next(rights, None)
        elif t_left < t_right:
            stats.unpaired_left += 1
            current_left = next(lefts, None)
        else:
            stats.unpaired_right += 1
            current_right = next(rights, None)
    # the frame in hand when the other stream ended has no partner; the rest are not read (a live camera
    # that still runs would never end)
    stats.unpaired_left += current_left is not None
    stats.unpaired_right += current_right is not None


def frame_period(stamps: Iterable[float]) -> float | None:
    """The median interval of increasing stamps, or None with fewer than two."""
    values = np.diff(np.asarray(list(stamps), dtype=np.float64))
    values = values[values > 0]
    return float(np.median(values)) if len(values) else None
