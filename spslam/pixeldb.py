"""The runtime pixel database: Mk sampled pixels of every tracked frame, stored compactly.

Storage per pixel, 9 bytes: pixel ``(u, v)`` as int16 x 2 (u = column, v = row), colour uint8 x 3,
depth as a 16-bit code of ``round(D * 5000)`` (1/5000 m = 0.2 mm steps, so at most 0.1 mm
rounding error, up to 65535 / 5000 = 13.107 m; stored in an int16 tensor as ``code - 32768``
because torch's uint16 supports few operations). Per frame, 12 more bytes: the frame id (int64)
and its pixel count (int32). 1000 frames at Mk = 15000 take 135 MB.

Frames occupy slots of a preallocated ``(capacity, Mk, ...)`` storage that doubles when full. A
frame with fewer than Mk valid-depth pixels keeps all of them (``count < Mk``); a frame without
valid depth is recorded with count 0 and never yields samples.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["PixelDB", "DEPTH_SCALE", "MAX_DEPTH"]

DEPTH_SCALE = 5000.0
"""Depth code units per metre."""
MAX_DEPTH = 65535 / DEPTH_SCALE
"""Largest storable depth (13.107 m); deeper readings are not sampled."""
_SHIFT = 32768


def _rand(shape: tuple[int, ...], generator: torch.Generator | None, device) -> Tensor:
    gdev = generator.device if generator is not None else device
    return torch.rand(shape, generator=generator, device=gdev).to(device)


class PixelDB:
    """Compact growable store of per-frame pixel samples."""

    # the slot arrays, (re)allocated together by _alloc
    _uv: Tensor
    _rgb: Tensor
    _depth: Tensor
    _count: Tensor
    _frame_ids: Tensor

    def __init__(self, per_frame: int = 15000, device: torch.device | str = "cpu",
                 min_depth: float = 0.0, max_depth: float = MAX_DEPTH, capacity: int = 16):
        if per_frame <= 0 or capacity <= 0:
            raise ValueError("per_frame and capacity must be positive")
        self.per_frame = int(per_frame)
        self.device = torch.device(device)
        self.min_depth, self.max_depth = float(min_depth), min(float(max_depth), MAX_DEPTH)
        self._n = 0
        self._slot: dict[int, int] = {}
        self._alloc(capacity)

    def _alloc(self, capacity: int) -> None:
        m, dev = self.per_frame, self.device
        new = {
            "uv": torch.zeros(capacity, m, 2, dtype=torch.int16, device=dev),
            "rgb": torch.zeros(capacity, m, 3, dtype=torch.uint8, device=dev),
            "depth": torch.zeros(capacity, m, dtype=torch.int16, device=dev),
            "count": torch.zeros(capacity, dtype=torch.int32, device=dev),
            "frame_ids": torch.zeros(capacity, dtype=torch.int64, device=dev),
        }
        for name, t in new.items():
            if hasattr(self, "_" + name):
                t[: self._n] = getattr(self, "_" + name)[: self._n]
            setattr(self, "_" + name, t)

    # ----------------------------------------------------------------- info
    def __len__(self) -> int:
        return self._n

    @property
    def capacity(self) -> int:
        return int(self._count.shape[0])

    @property
    def frame_ids(self) -> list[int]:
        """Stored frame ids, in insertion order."""
        return self._frame_ids[: self._n].tolist()

    @property
    def bytes_per_frame(self) -> int:
        """Storage bytes of one frame slot: 9 per pixel plus 12."""
        return self.per_frame * 9 + 12

    @property
    def nbytes(self) -> int:
        """Bytes of the allocated storage (all slots, used or not)."""
        return self.capacity * self.bytes_per_frame

    # ----------------------------------------------------------------- write
    def add_frame(self, frame_id: int, rgb: Tensor, depth: Tensor,
                  generator: torch.Generator | None = None) -> int:
        """Store up to ``per_frame`` random pixels with valid depth of a frame.

        Args:
            frame_id: unique id of the frame.
            rgb: (H, W, 3) uint8; depth: (H, W) float metres (valid: finite,
                ``min_depth < D <= max_depth``, at most 13.107 m).
            generator: drives the pixel choice (seeded by the caller).
        Returns:
            the number of pixels stored.
        """
        if depth.ndim != 2 or rgb.shape != (*depth.shape, 3):
            raise ValueError(f"expected rgb (H, W, 3) and depth (H, W), got {tuple(rgb.shape)}, "
                             f"{tuple(depth.shape)}")
        if rgb.dtype != torch.uint8:
            raise ValueError(f"rgb must be uint8, got {rgb.dtype}")
        if int(frame_id) in self._slot:
            raise ValueError(f"frame {frame_id} is already in the pixel database")
        depth = depth.to(self.device)
        valid = (torch.isfinite(depth) & (depth > max(self.min_depth, 0.0))
                 & (depth <= self.max_depth))
        flat = torch.nonzero(valid.reshape(-1)).squeeze(1)
        if flat.numel() > self.per_frame:
            gdev = generator.device if generator is not None else self.device
            perm = torch.randperm(flat.numel(), generator=generator, device=gdev)
            flat = flat[perm[: self.per_frame].to(self.device)]
        if self._n == self.capacity:
            self._alloc(2 * self.capacity)
        s, k, w = self._n, flat.numel(), depth.shape[1]
        self._uv[s, :k] = torch.stack([flat % w, flat // w], dim=-1).to(torch.int16)
        self._rgb[s, :k] = rgb.to(self.device).reshape(-1, 3)[flat]
        code = torch.round(depth.reshape(-1)[flat].double() * DEPTH_SCALE).clamp(0, 65535)
        self._depth[s, :k] = (code - _SHIFT).to(torch.int16)
        self._count[s] = k
        self._frame_ids[s] = int(frame_id)
        self._slot[int(frame_id)] = s
        self._n += 1
        return k

    # ----------------------------------------------------------------- read
    def _slots(self, frame_ids) -> Tensor:
        ids = frame_ids.tolist() if isinstance(frame_ids, Tensor) else list(frame_ids)
        try:
            return torch.tensor([self._slot[int(i)] for i in ids], dtype=torch.int64,
                                device=self.device)
        except KeyError as err:
            raise KeyError(f"frame {err.args[0]} is not in the pixel database") from None

    def _decode(self, slots: Tensor, idx: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        uv = self._uv[slots, idx].long()
        rgb = self._rgb[slots, idx].float() / 255.0
        depth = (self._depth[slots, idx].int() + _SHIFT).float() / DEPTH_SCALE
        return uv, rgb, depth

    def frame_pixels(self, frame_id: int) -> tuple[Tensor, Tensor, Tensor]:
        """All stored pixels of a frame: uv (k, 2) int64, rgb (k, 3) float in [0, 1], depth (k,)."""
        s = self._slots([frame_id])
        idx = torch.arange(int(self._count[s]), device=self.device)
        return self._decode(s.expand_as(idx), idx)

    def sample(self, frame_ids, n_per_frame: int, generator: torch.Generator | None = None
               ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Draw ``n_per_frame`` stored pixels (uniformly, with replacement) of each given frame.

        Args:
            frame_ids: sequence or (F,) tensor of stored frame ids.
        Returns:
            frame_idx (M,) int64 position in ``frame_ids`` of each pixel's frame, uv (M, 2) int64,
            rgb (M, 3) float in [0, 1], depth (M,) float metres; M = F * n_per_frame less the
            samples of frames without pixels.
        """
        slots = self._slots(frame_ids)
        f = slots.numel()
        count = self._count[slots].long()  # (F,)
        u = _rand((f, n_per_frame), generator, self.device)
        idx = torch.minimum((u * count[:, None]).long(), (count[:, None] - 1).clamp_min(0))
        frame_idx = torch.arange(f, device=self.device)[:, None].expand(f, n_per_frame)
        keep = (count[:, None] > 0).expand(f, n_per_frame)
        frame_idx, idx = frame_idx[keep], idx[keep]
        uv, rgb, depth = self._decode(slots[frame_idx], idx)
        return frame_idx, uv, rgb, depth

    # ----------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Tensor]:
        """Plain tensors of the used slots (safe for ``torch.load(weights_only=True)``)."""
        n = self._n
        return {
            "per_frame": torch.tensor(self.per_frame),
            "uv": self._uv[:n].clone(), "rgb": self._rgb[:n].clone(),
            "depth": self._depth[:n].clone(), "count": self._count[:n].clone(),
            "frame_ids": self._frame_ids[:n].clone(),
        }

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        """Replace the contents with a :meth:`state_dict` (per_frame must match)."""
        if int(state["per_frame"]) != self.per_frame:
            raise ValueError(f"pixel database per_frame {int(state['per_frame'])} != "
                             f"{self.per_frame}")
        n = int(state["count"].shape[0])
        self._n = 0
        del self._uv, self._rgb, self._depth, self._count, self._frame_ids
        self._alloc(max(n, 1))
        for name in ("uv", "rgb", "depth", "count", "frame_ids"):
            getattr(self, "_" + name)[:n] = state[name].to(self.device)
        self._n = n
        self._slot = {int(i): s for s, i in enumerate(self._frame_ids[:n].tolist())}
