"""A frozen, deterministic task-text encoder.

It stands in for Cosmos-Predict2.5's frozen text encoder (a large language model whose
weights cannot be loaded offline).  What the world-action model needs from it is only a
fixed map from a task sentence to a sequence of conditioning vectors that differs between
tasks; this encoder gives exactly that, with no trainable parameters:

* text is lower-cased and split into word tokens ``[a-z0-9]+``;
* each word is hashed with ``zlib.crc32`` (stable across processes and platforms, unlike
  Python's salted ``hash()``) into a row of a fixed table drawn from ``torch.Generator``
  seeded with ``seed``;
* a fixed sinusoidal position code is added so that word order matters;
* sequences are truncated / padded to ``max_tokens`` with a dedicated pad row.

The table and position code are buffers, so they travel with ``state_dict`` but never
receive gradients.
"""
from __future__ import annotations

import math
import re
import zlib

import torch
from torch import nn

_WORD = re.compile(r"[a-z0-9]+")


def tokenize(text: str) -> list[str]:
    return _WORD.findall(text.lower())


class TextEncoder(nn.Module):
    def __init__(self, dim: int = 128, max_tokens: int = 16, vocab_size: int = 4096, seed: int = 0):
        super().__init__()
        if dim < 2 or dim % 2:
            raise ValueError(f"TextEncoder.dim must be an even number >= 2, got {dim}")
        if max_tokens < 1:
            raise ValueError(f"TextEncoder.max_tokens must be >= 1, got {max_tokens}")
        self.dim, self.max_tokens, self.vocab_size, self.seed = dim, max_tokens, vocab_size, seed
        g = torch.Generator().manual_seed(seed)
        table = torch.randn(vocab_size + 1, dim, generator=g)          # row vocab_size = pad
        self.register_buffer("table", table, persistent=True)          # (V + 1, dim)
        pos = torch.arange(max_tokens, dtype=torch.float32)[:, None]    # (L, 1)
        freq = torch.exp(-math.log(10000.0) * torch.arange(0, dim, 2, dtype=torch.float32) / dim)
        pe = torch.zeros(max_tokens, dim)
        pe[:, 0::2] = torch.sin(pos * freq)
        pe[:, 1::2] = torch.cos(pos * freq)
        self.register_buffer("pos", 0.5 * pe, persistent=True)         # (L, dim)

    def token_ids(self, text: str) -> list[int]:
        ids = [zlib.crc32(w.encode("utf-8")) % self.vocab_size for w in tokenize(text)]
        ids = ids[: self.max_tokens]
        return ids + [self.vocab_size] * (self.max_tokens - len(ids))

    @torch.no_grad()
    def encode(self, texts: list[str] | tuple[str, ...]) -> torch.Tensor:  # (B, L, dim)
        if isinstance(texts, str):
            raise TypeError("TextEncoder.encode takes a list of strings, got a single str")
        ids = torch.tensor([self.token_ids(t) for t in texts], dtype=torch.long,
                           device=self.table.device)                   # (B, L)
        return self.table[ids] + self.pos[None]                         # (B, L, dim)

    def forward(self, texts: list[str]) -> torch.Tensor:  # (B, L, dim)
        return self.encode(texts)
