"""Lab Streaming Layer (pylsl, the optional `stream` extra): import on demand, and a loopback-only
configuration.

liblsl finds streams by multicast and broadcast on the local network unless its configuration file says
otherwise. It reads the file named by the LSLAPICFG environment variable (else lsl_api.cfg in the working folder,
~/lsl_api/lsl_api.cfg, /etc/lsl_api/lsl_api.cfg) once, when the library first starts, so the variable must be set
before the first LSL call. `LOOPBACK_CONFIG` keeps every packet on this machine: resolve scope 'machine', the
only multicast / known-peer address 127.0.0.1, IPv6 off. A lab that streams between machines writes its own file
with ResolveScope = site (or link) and its hosts in KnownPeers, and points LSLAPICFG at it.
"""

from __future__ import annotations

import os
from pathlib import Path

#: liblsl configuration that keeps discovery and data on the loopback interface.
LOOPBACK_CONFIG = """[ports]
IPv6 = disable

[multicast]
ResolveScope = machine
MachineAddresses = {127.0.0.1}
ListenAddress = 127.0.0.1

[lab]
KnownPeers = {127.0.0.1}
SessionID = brainslam-ti-loopback
"""


class LslUnavailable(ValueError):
    """pylsl (the `stream` extra) is not installed, or its liblsl cannot be loaded (a usage error: exit 2)."""


def require_pylsl():
    """The pylsl module, or LslUnavailable saying how to install it."""
    try:
        import pylsl
    except (ImportError, RuntimeError, OSError) as exc:
        raise LslUnavailable(f"LSL sources and sinks need pylsl: pip install 'brainslam-ti[stream]' ({exc})") from None
    return pylsl


def write_loopback_config(path: str | Path) -> Path:
    """Write `LOOPBACK_CONFIG` to path and return it (point LSLAPICFG at it before the first LSL call)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(LOOPBACK_CONFIG)
    return path


def config_in_use() -> str | None:
    """The LSLAPICFG file liblsl will read, or None when the variable is unset (liblsl's default search)."""
    return os.environ.get("LSLAPICFG")
