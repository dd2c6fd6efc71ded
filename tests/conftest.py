import os
import sys

import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(1234)


@pytest.fixture
def no_compiler(monkeypatch, tmp_path):
    """``no_compiler(module)``: make a compiled kernel's module (``problems.rocksample_kernel``,
    ``torchact.node_kernel``) build afresh with a C compiler that does not exist, in an empty cache."""
    def forget(module):
        monkeypatch.setattr(module, "_TRIED", False)
        monkeypatch.setattr(module, "_LIB", None)
        monkeypatch.setattr(module, "REASON", "")
        monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
        monkeypatch.setenv("TORCHACT_CACHE", str(tmp_path / "cache"))
        monkeypatch.setenv("HOME", str(tmp_path))
    return forget
