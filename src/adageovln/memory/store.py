"""The GFM-KV memory: per global layer, the retained post-norm post-RoPE keys and the values of
earlier frames, with a token id per retained entry, and exact byte accounting.

Layout of one frame's tokens (`TokenLayout`): `num_special` special tokens (camera, then registers)
followed by `grid_h * grid_w` patch tokens in row-major order. A token is identified by
`id = frame_index * tokens_per_frame + slot`, so frame index, patch index and the special flag are
all recovered from one int64 per retained entry and never depend on how many tokens are cached.

Batch size 1 only (one memory per episode). Per layer the tensors are
`keys, values: [H, N, head_dim]` and `ids: [H, N]` (int64); N is the same for every head of a layer,
but heads may hold different tokens (InfiniteVGGT prunes per head).

Storage grows in place (capacity doubles), so appending a frame never copies the retained cache,
and a step's attention reads a view of the buffer. Eviction compacts the kept entries to the front
in one of two ways:
- `keep(index)`: keeps entries in the given order; it moves only the entries from the first changed
  position on (an unchanged prefix is not copied).
- `retain(mask)`: keeps the masked entries as a set. Kept entries already inside the new length stay
  where they are and each kept entry beyond it fills one evicted hole, so a step that evicts E entries
  moves at most E entries per head, whatever the cache size. Entries are then no longer in time order;
  global attention is invariant to key order (RoPE is applied per token before caching), and `ids`
  always say which frame and slot every entry came from. The retention policies use `retain`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

MB = 10**6  # the paper's tables use MB = 10^6 bytes


@dataclass(frozen=True)
class TokenLayout:
    """Token layout of one frame. `tokens_per_frame = num_special + grid_h * grid_w`."""

    num_special: int
    grid_h: int
    grid_w: int

    @property
    def num_patches(self) -> int:
        return self.grid_h * self.grid_w

    @property
    def tokens_per_frame(self) -> int:
        return self.num_special + self.num_patches

    def frame_ids(self, frame_index: int, device: torch.device | str = "cpu") -> torch.Tensor:
        """Token ids of every token of one frame, `[tokens_per_frame]` int64."""
        start = frame_index * self.tokens_per_frame
        return torch.arange(start, start + self.tokens_per_frame, dtype=torch.int64, device=device)

    def frame_of(self, ids: torch.Tensor) -> torch.Tensor:
        """Frame index of each token id (same shape as `ids`)."""
        return torch.div(ids, self.tokens_per_frame, rounding_mode="floor")

    def slot_of(self, ids: torch.Tensor) -> torch.Tensor:
        """Position of each token inside its frame, in [0, tokens_per_frame)."""
        return torch.remainder(ids, self.tokens_per_frame)

    def is_special(self, ids: torch.Tensor) -> torch.Tensor:
        """True for camera and register tokens."""
        return self.slot_of(ids) < self.num_special

    def patch_index(self, ids: torch.Tensor) -> torch.Tensor:
        """Row-major patch index (row * grid_w + col) of each token, -1 for special tokens."""
        slot = self.slot_of(ids)
        return torch.where(slot < self.num_special, torch.full_like(slot, -1), slot - self.num_special)


class LayerKV:
    """Retained K/V of one global-attention layer, grown in place."""

    def __init__(
        self,
        num_heads: int,
        head_dim: int,
        dtype: torch.dtype,
        device: torch.device | str = "cpu",
        initial_capacity: int = 0,
    ) -> None:
        self.num_heads = num_heads
        self.head_dim = head_dim
        self.dtype = dtype
        self.device = torch.device(device)
        self.length = 0
        self._k = torch.empty(num_heads, initial_capacity, head_dim, dtype=dtype, device=self.device)
        self._v = torch.empty_like(self._k)
        self._ids = torch.empty(num_heads, initial_capacity, dtype=torch.int64, device=self.device)
        self._norms: torch.Tensor | None = None  # [H, capacity] float32 ‖k‖, once `key_norms` was asked for

    @property
    def _buffers(self) -> list[str]:
        """Names of the per-entry buffers that move together."""
        return ["_k", "_v", "_ids"] + (["_norms"] if self._norms is not None else [])

    @property
    def capacity(self) -> int:
        return self._k.shape[1]

    @property
    def keys(self) -> torch.Tensor:
        """`[H, N, head_dim]`, a view of the buffer (post-norm, post-RoPE)."""
        return self._k[:, : self.length]

    @property
    def values(self) -> torch.Tensor:
        """`[H, N, head_dim]`, a view of the buffer."""
        return self._v[:, : self.length]

    @property
    def ids(self) -> torch.Tensor:
        """`[H, N]` int64 token ids (see `TokenLayout`)."""
        return self._ids[:, : self.length]

    def key_norms(self) -> torch.Tensor:
        """`[H, N]` float32 L2 norm of every retained key, kept incrementally.

        The first call computes them for the entries held and from then on the layer keeps them:
        each appended frame's norms are computed once on `append`, and `keep` / `retain` move
        them with their entries, so a policy that reads them every step (`infinite`) never
        re-normalises the whole memory. Equal to `keys.float().norm(dim=-1)`.
        """
        if self._norms is None:
            self._norms = torch.empty(self.num_heads, self.capacity, dtype=torch.float32, device=self.device)
            self._norms[:, : self.length] = self.keys.float().norm(dim=-1)
        return self._norms[:, : self.length]

    @property
    def nbytes(self) -> int:
        """Exact bytes of the retained K and V (ids and spare capacity are not counted)."""
        return 2 * self.num_heads * self.length * self.head_dim * self._k.element_size()

    def reserve(self, capacity: int) -> None:
        """Grow the buffer to hold `capacity` entries now (e.g. budget + one frame), so that later
        appends never reallocate. Never shrinks."""
        self._reserve(capacity, exact=True)

    def _reserve(self, needed: int, exact: bool = False) -> None:
        if needed <= self.capacity:
            return
        capacity = needed if exact else max(needed, 2 * self.capacity, 16)
        for name in self._buffers:
            old = getattr(self, name)
            new = old.new_empty((old.shape[0], capacity, *old.shape[2:]))
            new[:, : self.length] = old[:, : self.length]
            setattr(self, name, new)

    def append(self, k: torch.Tensor, v: torch.Tensor, ids: torch.Tensor) -> None:
        """Append one frame's tokens. `k, v: [H, P, head_dim]`; `ids: [P]` (shared by all heads)."""
        if k.shape != v.shape or k.shape[0] != self.num_heads or k.shape[2] != self.head_dim:
            raise ValueError(
                f"LayerKV.append: k {tuple(k.shape)} / v {tuple(v.shape)} must both be "
                f"[{self.num_heads}, P, {self.head_dim}]"
            )
        if ids.shape != (k.shape[1],):
            raise ValueError(f"LayerKV.append: ids {tuple(ids.shape)} must be [{k.shape[1]}]")
        p = k.shape[1]
        self._reserve(self.length + p)
        end = self.length + p
        self._k[:, self.length : end] = k
        self._v[:, self.length : end] = v
        self._ids[:, self.length : end] = ids
        if self._norms is not None:
            self._norms[:, self.length : end] = self._k[:, self.length : end].float().norm(dim=-1)
        self.length = end

    def keep(self, index: torch.Tensor) -> None:
        """Keep only the entries at `index` (positions into the current N), in the given order.

        `index: [M]` keeps the same positions in every head; `[H, M]` keeps per head. Ascending
        positions keep the memory in its current order.
        """
        if index.dim() == 1:
            index = index.unsqueeze(0).expand(self.num_heads, -1)
        elif index.dim() != 2 or index.shape[0] != self.num_heads:
            raise ValueError(f"LayerKV.keep: index must be [M] or [{self.num_heads}, M], got {tuple(index.shape)}")
        m = index.shape[1]
        if m and (int(index.min()) < 0 or int(index.max()) >= self.length):
            raise IndexError(f"LayerKV.keep: positions must lie in [0, {self.length})")
        # Entries before the first changed position are already in place: copy only from there.
        changed = (index != torch.arange(m, device=index.device)).any(dim=0)
        start = int(torch.nonzero(changed)[0]) if bool(changed.any()) else m
        if start < m:
            tail = index[:, start:]
            gather = tail.unsqueeze(-1).expand(-1, -1, self.head_dim)
            k = torch.gather(self.keys, 1, gather)
            v = torch.gather(self.values, 1, gather)
            ids = torch.gather(self.ids, 1, tail)
            if self._norms is not None:
                self._norms[:, start:m] = torch.gather(self._norms[:, : self.length], 1, tail)
            self._k[:, start:m] = k
            self._v[:, start:m] = v
            self._ids[:, start:m] = ids
        self.length = m

    def retain(self, mask: torch.Tensor) -> None:
        """Keep the entries where `mask` is True, as a set (order not preserved, see module doc).

        `mask: [N]` bool keeps the same positions in every head; `[H, N]` keeps per head, and then
        every head must keep the same number of entries. Moves at most (number evicted) entries per head.
        """
        n = self.length
        if mask.dtype != torch.bool or mask.shape not in ((n,), (self.num_heads, n)):
            raise ValueError(
                f"LayerKV.retain: mask must be bool [{n}] or [{self.num_heads}, {n}], "
                f"got {mask.dtype} {tuple(mask.shape)}"
            )
        if mask.dim() == 1:
            m = int(mask.sum())
            if m == n:
                return
            holes = torch.nonzero(~mask[:m]).squeeze(1)
            movers = torch.nonzero(mask[m:]).squeeze(1) + m
            if holes.numel():
                rows = torch.arange(self.num_heads, device=holes.device)[:, None] * self.capacity
                self._move_rows((rows + holes).reshape(-1), (rows + movers).reshape(-1))
            self.length = m
            return
        counts = mask.sum(dim=1)
        m = int(counts[0])
        if bool((counts != m).any()):
            raise ValueError(f"LayerKV.retain: every head must keep the same number of entries, got {counts.tolist()}")
        if m == n:
            return
        # Per head, the i-th hole below m takes the i-th kept entry at or beyond m. nonzero() lists
        # (head, position) pairs head-major and position-ascending, and each head has as many holes
        # as movers, so the two lists pair up head by head.
        hole_h, hole_p = torch.nonzero(~mask[:, :m], as_tuple=True)
        move_h, move_p = torch.nonzero(mask[:, m:], as_tuple=True)
        if hole_h.numel():
            cap = self.capacity
            self._move_rows(hole_h * cap + hole_p, move_h * cap + move_p + m)
        self.length = m

    def _move_rows(self, holes: torch.Tensor, movers: torch.Tensor) -> None:
        """Copy the entries at flat rows `movers` to flat rows `holes` (row = head · capacity + position)."""
        rows = self.num_heads * self.capacity
        for name in self._buffers:
            buffer = getattr(self, name)
            flat = buffer.view(rows, *buffer.shape[2:])
            flat.index_copy_(0, holes, flat.index_select(0, movers))


class KVMemory:
    """The GFM-KV memory of one stream: one `LayerKV` per global layer, plus the frame count."""

    def __init__(
        self,
        layout: TokenLayout,
        num_layers: int,
        num_heads: int,
        head_dim: int,
        dtype: torch.dtype,
        device: torch.device | str = "cpu",
    ) -> None:
        self.layout = layout
        self.layers = [LayerKV(num_heads, head_dim, dtype, device) for _ in range(num_layers)]
        self.frames_seen = 0  # frames appended so far; the next frame gets this index

    def __len__(self) -> int:
        return len(self.layers)

    def reserve(self, tokens_per_layer: list[int]) -> None:
        """Pre-allocate every layer's buffer (`LayerKV.reserve`), e.g. to B_g + tokens_per_frame."""
        if len(tokens_per_layer) != len(self.layers):
            raise ValueError(f"KVMemory.reserve: {len(tokens_per_layer)} capacities for {len(self.layers)} layers")
        for layer, capacity in zip(self.layers, tokens_per_layer):
            layer.reserve(capacity)

    def layer_tokens(self) -> list[int]:
        """Retained tokens per layer (per head)."""
        return [layer.length for layer in self.layers]

    def layer_bytes(self) -> list[int]:
        """Exact retained K+V bytes per layer."""
        return [layer.nbytes for layer in self.layers]

    @property
    def nbytes(self) -> int:
        """Exact retained K+V bytes over all layers."""
        return sum(self.layer_bytes())

    def frames_held(self, layer: int) -> torch.Tensor:
        """Sorted unique frame indices with at least one retained token in `layer` (any head)."""
        return torch.unique(self.layout.frame_of(self.layers[layer].ids))
