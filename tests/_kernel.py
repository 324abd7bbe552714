"""The compiled module of ``model.linear=fused`` for the tests that need it."""

from __future__ import annotations

import pytest


def kernel_or_skip(use_kernel: bool):
    """The compiled FusedMLP pass where asked for: it must build wherever a C++ compiler and ninja exist."""
    import shutil

    from torch.utils.cpp_extension import is_ninja_available

    from scarlib.algorithms.layers import fused_kernel

    if not use_kernel:
        return None
    if fused_kernel() is None:
        assert not (shutil.which("c++") and is_ninja_available()), "the fused kernel failed to build"
        pytest.skip("no C++ compiler or ninja: the compiled FusedMLP pass cannot be built here")
    return fused_kernel()
