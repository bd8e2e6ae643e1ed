"""Arithmetic modes of the model's forward and backward passes, shared by training and planning.

``fp32`` leaves torch as it is (float32, torch's own TF32 defaults: off for matmuls, on for
cuDNN convolutions); ``tf32`` turns TF32 tensor cores on for CUDA matmuls and convolutions
(global torch flags, restored on exit; no effect on the CPU); ``bf16-autocast`` runs eligible
ops in bfloat16 under :func:`torch.autocast` (TF32 off) while weights, optimiser state and
losses stay float32. Measured on an H100 in ``benchmarks/RESULTS.md``.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch

PRECISIONS = ("fp32", "tf32", "bf16-autocast")
"""The modes of :func:`arithmetic`."""


@contextmanager
def arithmetic(precision: str, device: torch.device) -> Iterator[None]:
    """Run the enclosed model code in ``precision`` (one of :data:`PRECISIONS`) on ``device``."""
    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}; choose one of {PRECISIONS}")
    if precision == "fp32":
        yield
        return
    flags = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = precision == "tf32"
    try:
        with torch.autocast(device.type, torch.bfloat16, enabled=precision == "bf16-autocast"):
            yield
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = flags
