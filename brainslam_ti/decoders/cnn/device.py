"""The torch device a decoder trains and decodes on: `--device auto|cpu|cuda|mps`."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # torch is imported where a device is resolved: the CLI's parser needs only DEVICES
    import torch

#: Names accepted by `resolve_device`; cpu is the default (the tested one).
DEVICES = ("auto", "cpu", "cuda", "mps")


def _available(kind: str) -> bool:
    import torch

    if kind == "cuda":
        return torch.cuda.is_available()
    if kind == "mps":
        return torch.backends.mps.is_available()
    return True


def resolve_device(name: str = "cpu") -> torch.device:
    """torch.device for a name of DEVICES: auto picks cuda, else mps, else cpu; ValueError (naming the device)
    when a named one is not available or the name is unknown."""
    import torch

    if name not in DEVICES:
        raise ValueError(f"device must be one of {', '.join(DEVICES)}, got {name!r}")
    if name == "auto":
        name = next(kind for kind in ("cuda", "mps", "cpu") if _available(kind))
    elif not _available(name):
        raise ValueError(f"--device {name}: no {name} device is available to torch {torch.__version__} here; "
                         "use --device cpu or auto")
    return torch.device(name)


def fused_adam_supported(device: torch.device) -> bool:
    """Whether torch's fused Adam runs on `device` (cpu and cuda; mps is left to the default implementation)."""
    return device.type in ("cpu", "cuda")
