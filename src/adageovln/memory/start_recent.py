"""`start_recent`: JanusVLN's hybrid incremental update — the first S frames and the most recent R.

Frame granularity: a frame's tokens (camera, registers, patches) are kept or dropped together, in
every layer and head alike. After the selection of frame t the memory holds frames
{0 … S−1} ∪ {t−R+1 … t}; while t + 1 ≤ S + R nothing is evicted. The budget is in frames, so the
same preset holds more bytes at larger frame sizes. Presets: `start_recent_8+24`, `start_recent_8+48`
(JanusVLN's code uses 8 + 48; `start_recent` alone is 8 + 48).
"""

from __future__ import annotations

from functools import partial

from adageovln.memory.retention import FrameEvidence, RetentionPolicy, register_retention
from adageovln.memory.store import KVMemory


class StartRecentRetention(RetentionPolicy):
    name = "start_recent"

    def __init__(self, start_frames: int = 8, recent_frames: int = 48) -> None:
        super().__init__()
        if start_frames < 0 or recent_frames < 1:
            raise ValueError(f"start_recent: need start_frames >= 0 and recent_frames >= 1, got {start_frames}+{recent_frames}")
        self.start_frames = start_frames
        self.recent_frames = recent_frames

    def evict(self, memory: KVMemory, evidence: FrameEvidence) -> None:
        newest = evidence.frame_index
        if newest + 1 <= self.start_frames + self.recent_frames:
            return
        oldest_recent = newest - self.recent_frames + 1
        for layer in memory.layers:
            frame = memory.layout.frame_of(layer.ids[0])
            layer.retain((frame < self.start_frames) | (frame >= oldest_recent))


register_retention("start_recent", StartRecentRetention)
register_retention("start_recent_8+24", partial(StartRecentRetention, 8, 24))
register_retention("start_recent_8+48", partial(StartRecentRetention, 8, 48))
