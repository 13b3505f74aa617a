"""GeometryStream: one streaming VGGT session per episode (batch size 1).

`step(frame)` runs frame t through the aggregator with causal global attention over the retained
K/V memory of earlier frames plus frame t's own tokens, runs only the heads that were asked for,
then hands the candidate memory M_{t-1} ∪ KV_t to the retention policy, which evicts in place. The
memory holds, per global layer, post-norm post-RoPE K and V with a token id per entry (frame index,
slot; see `adageovln.memory.TokenLayout`); frame indices are counted by the stream, never derived
from the cache length.

With the `full` policy, streaming equals the frame-causal batch forward `VGGT(images, causal=True)`.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import torch

from adageovln.constants import FUSION_DEPTHS
from adageovln.geometry.heads import CameraTrunkCache
from adageovln.geometry.model import VGGT
from adageovln.memory import FrameEvidence, FullRetention, KVMemory, LayerKV, RetentionPolicy, TokenLayout

CAMERA_MODES = ("causal", "streamvggt")

_EVIDENCE_HEADS = {"depth": "depth", "depth_conf": "depth", "point_conf": "point", "pose_enc": "camera"}


@dataclass
class StreamStep:
    """Outputs of one streaming step for frame `frame_index` (batch axis removed).

    - `features`: requested aggregator depth -> patch tokens `[grid_h·grid_w, 2C]`.
    - `depth [H, W]`, `depth_conf [H, W]`, `world_points [H, W, 3]`, `point_conf [H, W]`,
      `pose_enc [9]`, `pose_enc_list [iterations, 9]`: present when their head ran, else None.
    - `new_kv`: per global layer, this frame's `(K, V)`, each `[H, P, head_dim]` (K post-norm, post-RoPE).
    - `candidate_bytes` / `memory_bytes`: KV bytes before / after retention; `camera_cache_bytes`.
    - `seconds`: wall time of `gfm` (aggregator + heads) and `retention`.
    """

    frame_index: int
    features: dict[int, torch.Tensor]
    new_kv: list[tuple[torch.Tensor, torch.Tensor]]
    candidate_bytes: int
    memory_bytes: int
    camera_cache_bytes: int = 0
    depth: torch.Tensor | None = None
    depth_conf: torch.Tensor | None = None
    world_points: torch.Tensor | None = None
    point_conf: torch.Tensor | None = None
    pose_enc: torch.Tensor | None = None
    pose_enc_list: torch.Tensor | None = None
    seconds: dict[str, float] = field(default_factory=dict)


class _LayerAppender:
    """Adapts one `LayerKV` to the attention's cache protocol for a single frame."""

    def __init__(self, layer: LayerKV, ids: torch.Tensor) -> None:
        self.layer = layer
        self.ids = ids
        self.new: tuple[torch.Tensor, torch.Tensor] | None = None

    def extend(self, k: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        self.new = (k[0], v[0])
        self.layer.append(k[0], v[0], self.ids)
        return self.layer.keys.unsqueeze(0), self.layer.values.unsqueeze(0)


class GeometryStream:
    """Streaming session over a frozen VGGT.

    - `depths`: aggregator depths whose patch tokens `step` returns (the policy uses 11, 17, 23).
    - `heads`: subset of ("depth", "point", "camera") to run; heads the retention policy needs
      (its `needs`) are added automatically.
    - `camera_mode`: "causal" (each refinement iteration attends to the same iteration of earlier
      frames: equals the frame-causal batch forward) or "streamvggt" (StreamVGGT's inference, whose
      camera cache also holds the frame's earlier iterations). The camera cache is small (one
      token per iteration and trunk block per frame) and is not subject to retention.
    """

    def __init__(
        self,
        model: VGGT,
        retention: RetentionPolicy | None = None,
        depths: Iterable[int] = FUSION_DEPTHS,
        heads: Iterable[str] = ("depth", "point"),
        camera_mode: str = "causal",
    ) -> None:
        if camera_mode not in CAMERA_MODES:
            raise ValueError(f"camera_mode must be one of {CAMERA_MODES}, got {camera_mode!r}")
        self.model = model.eval()
        self.retention = retention or FullRetention()
        self.depths = tuple(depths)
        wanted = set(model.check_heads(heads)) | {_EVIDENCE_HEADS[n] for n in self.retention.needs if n in _EVIDENCE_HEADS}
        self.heads = model.check_heads(h for h in ("camera", "depth", "point") if h in wanted)
        self.evidence_depths = tuple(sorted(set(self.retention.needs_depths)))
        self._keep = model.layers_needed(self.heads, self.depths + self.evidence_depths)
        self.camera_mode = camera_mode
        self.memory: KVMemory | None = None
        self._camera_caches: list[list[CameraTrunkCache]] = []
        self.reset()

    @property
    def frames_seen(self) -> int:
        return 0 if self.memory is None else self.memory.frames_seen

    def reset(self) -> None:
        """Start a new episode: empty memory, frame index 0."""
        self.memory = None
        self.retention.reset()
        cam = self.model.camera_head
        if cam is None:
            self._camera_caches = []
        elif self.camera_mode == "causal":
            self._camera_caches = [
                [CameraTrunkCache() for _ in cam.trunk] for _ in range(cam.config.num_iterations)
            ]
        else:
            shared = [CameraTrunkCache() for _ in cam.trunk]
            self._camera_caches = [shared] * cam.config.num_iterations

    def _new_memory(self, grid_h: int, grid_w: int) -> KVMemory:
        cfg = self.model.config
        param = self.model.aggregator.camera_token
        layout = TokenLayout(cfg.num_special_tokens, grid_h, grid_w)
        return KVMemory(layout, cfg.depth, cfg.num_heads, cfg.head_dim, param.dtype, param.device)

    def camera_cache_bytes(self) -> int:
        unique = {id(c): c for caches in self._camera_caches for c in caches}
        return sum(c.nbytes for c in unique.values())

    @torch.no_grad()
    def step(self, frame: torch.Tensor) -> StreamStep:
        """Run one frame. `frame: float [3, H, W]` (or `[1, 3, H, W]`) in [0, 1], H and W multiples of 14."""
        if frame.dim() == 4 and frame.shape[0] == 1:
            frame = frame[0]
        if frame.dim() != 3 or frame.shape[0] != 3:
            raise ValueError(f"GeometryStream.step: frame must be [3, H, W] in [0, 1], got {tuple(frame.shape)}")
        h, w = frame.shape[-2:]
        grid_h, grid_w = self.model.aggregator.grid(h, w)
        if self.memory is None:
            self.memory = self._new_memory(grid_h, grid_w)
        memory = self.memory
        if (memory.layout.grid_h, memory.layout.grid_w) != (grid_h, grid_w):
            raise ValueError(
                f"GeometryStream.step: frame {h}×{w} gives a {grid_h}×{grid_w} patch grid, but this "
                f"episode started with {memory.layout.grid_h}×{memory.layout.grid_w}; call reset() first"
            )
        t = memory.frames_seen
        device = self.model.aggregator.camera_token.device
        started = time.perf_counter()
        ids = memory.layout.frame_ids(t, device)
        appenders = [_LayerAppender(layer, ids) for layer in memory.layers]
        layers, patches = self.model.aggregator.stream_step(frame.unsqueeze(0).to(device), t, appenders, self._keep)
        memory.frames_seen = t + 1
        heads = self.model.run_heads(layers, (h, w), self.heads, causal=True, camera_caches=self._camera_caches or None)
        start = self.model.aggregator.patch_start_idx
        want = set(self.depths) | set(self.evidence_depths)
        patch_features = {d: layers[d][0, 0, start:] for d in want}
        result = StreamStep(
            frame_index=t,
            features={d: patch_features[d] for d in self.depths},
            new_kv=[a.new for a in appenders],
            candidate_bytes=memory.nbytes,
            memory_bytes=0,
            camera_cache_bytes=self.camera_cache_bytes(),
        )
        if "depth" in heads:
            result.depth, result.depth_conf = heads["depth"][0, 0, ..., 0], heads["depth_conf"][0, 0]
        if "world_points" in heads:
            result.world_points, result.point_conf = heads["world_points"][0, 0], heads["world_points_conf"][0, 0]
        if "pose_enc" in heads:
            result.pose_enc = heads["pose_enc"][0, 0]
            result.pose_enc_list = torch.stack([p[0, 0] for p in heads["pose_enc_list"]])
        gfm_done = time.perf_counter()
        evidence = FrameEvidence(
            frame_index=t,
            features={d: patch_features[d] for d in self.evidence_depths},
            depth=result.depth,
            depth_conf=result.depth_conf,
            point_conf=result.point_conf,
            pose_enc=result.pose_enc,
            patch_embed_tokens=patches[0] if "patch_embed_tokens" in self.retention.needs else None,
        )
        self.retention.select(memory, evidence)
        result.memory_bytes = memory.nbytes
        result.seconds = {"gfm": gfm_done - started, "retention": time.perf_counter() - gfm_done}
        return result

    def run(self, frames: Sequence[torch.Tensor] | torch.Tensor) -> list[StreamStep]:
        """Stream every frame of `frames: [S, 3, H, W]` (or a sequence of `[3, H, W]`)."""
        return [self.step(f) for f in frames]
