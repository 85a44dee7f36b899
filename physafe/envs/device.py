"""Which torch device a simulation, a lookahead or a training run uses."""

from __future__ import annotations

import torch

DEVICE_KINDS = ("cpu", "cuda")


def check_device(device: str | torch.device) -> torch.device:
    """``torch.device`` for ``"cpu"``, ``"cuda"`` or ``"cuda:<index>"``.

    A CUDA device is refused with a clear error where this torch has no usable CUDA (a
    CPU-only build, no driver, no GPU) or the index is out of range.
    """
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"device = {device!r}: allowed 'cpu', 'cuda', 'cuda:<index>'") \
            from None
    if dev.type not in DEVICE_KINDS:
        raise ValueError(f"device = {device!r}: allowed 'cpu', 'cuda', 'cuda:<index>'")
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device = {device!r}: CUDA is not available here (torch "
                             f"{torch.__version__}, CUDA build {torch.version.cuda}); "
                             "use 'cpu'")
        count = torch.cuda.device_count()
        if dev.index is not None and dev.index >= count:
            raise ValueError(f"device = {device!r}: this machine has {count} CUDA "
                             f"device(s); allowed index range [0, {count - 1}]")
    return dev
