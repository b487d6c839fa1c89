import hashlib
import subprocess
import sys

import pytest
import torch

from hapticwam.data.schema import TASK_TEXT
from hapticwam.models.text import TextEncoder, tokenize


def _digest(t: torch.Tensor) -> str:
    return hashlib.sha256(t.numpy().tobytes()).hexdigest()


def test_shape_and_no_trainable_parameters():
    enc = TextEncoder(dim=64, max_tokens=12)
    out = enc.encode(list(TASK_TEXT.values()))
    assert out.shape == (3, 12, 64) and out.dtype == torch.float32
    assert sum(p.numel() for p in enc.parameters()) == 0
    assert {"table", "pos"} <= set(enc.state_dict())
    assert not out.requires_grad


def test_deterministic_across_processes():
    texts = list(TASK_TEXT.values())
    here = _digest(TextEncoder(dim=32, max_tokens=10).encode(texts))
    code = ("import hashlib, torch; from hapticwam.models.text import TextEncoder; "
            f"t = TextEncoder(dim=32, max_tokens=10).encode({texts!r}); "
            "print(hashlib.sha256(t.numpy().tobytes()).hexdigest())")
    # a different hash seed must not matter (the encoder uses zlib.crc32, not hash())
    env = {"PYTHONHASHSEED": "12345", "PATH": "/usr/bin:/bin"}
    there = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           env=env, check=True, cwd=str(__import__("pathlib").Path(__file__).parents[2]))
    assert there.stdout.strip() == here


def test_different_tasks_differ_and_case_punctuation_do_not():
    enc = TextEncoder(dim=64, max_tokens=16)
    a, b, c = enc.encode(list(TASK_TEXT.values()))
    for x, y in ((a, b), (a, c), (b, c)):
        assert (x - y).abs().max() > 0.5
    same = enc.encode(["Pick the EGG, and place it on the tray!", TASK_TEXT["egg"]])
    assert torch.equal(same[0], same[1])
    assert tokenize("Pick the EGG!") == ["pick", "the", "egg"]


def test_word_order_truncation_padding_and_seed():
    enc = TextEncoder(dim=16, max_tokens=3)
    x = enc.encode(["egg tray", "tray egg", "a b c d e", ""])
    assert not torch.allclose(x[0], x[1])
    assert torch.equal(enc.encode(["a b c"])[0], x[2])            # truncated to 3 tokens
    assert torch.equal(x[3], enc.table[enc.vocab_size][None] + enc.pos)   # all pad rows
    other = TextEncoder(dim=16, max_tokens=3, seed=1).encode(["egg tray"])
    assert not torch.allclose(other[0], x[0])
    with pytest.raises(TypeError):
        enc.encode("egg tray")
