"""WebRTC plumbing shared by the WHIP server and the WHIP client (aiortc, aioice).

* :func:`host_addresses`: which local addresses ICE gathers host candidates on, for the
  peer connections negotiated inside the ``with`` block. aioice gathers on every
  interface but loopback and has no option for it; lipstream must gather only on the
  configured interfaces (and on loopback, for a loopback-only service and its tests), so
  ``aioice.ice.get_host_addresses`` is wrapped once (:func:`_install`) to read the
  addresses from a context variable. Outside a ``with`` block aioice behaves as usual.
  aiortc gathers in ``setLocalDescription``, in the task that awaits it (and tasks it
  starts, which copy the context), so the block must enclose that call.
* :func:`ice_servers`: STUN/TURN servers as aiortc takes them. An empty list, never
  aiortc's default (Google's public STUN server): nothing is contacted that the
  settings did not name.
* :func:`rewrite_candidates`: the public address of a 1:1 NAT in the answer's host
  candidates.
"""

from __future__ import annotations

import contextlib
import contextvars
import ipaddress
import re
from collections.abc import Iterator, Sequence
from typing import Final

import aioice.ice
from aiortc import RTCConfiguration, RTCIceServer

_ADDRESSES: contextvars.ContextVar[tuple[str, ...] | None] = contextvars.ContextVar(
    "lipstream_ice_host_addresses", default=None
)
_installed = False


def _install() -> None:
    global _installed
    if _installed:
        return
    original = aioice.ice.get_host_addresses

    def get_host_addresses(use_ipv4: bool, use_ipv6: bool) -> list[str]:
        chosen = _ADDRESSES.get()
        if chosen is None:
            return original(use_ipv4, use_ipv6)
        out = []
        for a in chosen:
            v = ipaddress.ip_address(a).version
            if (v == 4 and use_ipv4) or (v == 6 and use_ipv6):
                out.append(a)
        return out

    aioice.ice.get_host_addresses = get_host_addresses
    _installed = True


def local_addresses() -> list[str]:
    """Every address aioice would gather on by itself (all interfaces but loopback)."""
    _install()
    token = _ADDRESSES.set(None)
    try:
        return aioice.ice.get_host_addresses(True, True)
    finally:
        _ADDRESSES.reset(token)


@contextlib.contextmanager
def host_addresses(addresses: Sequence[str]) -> Iterator[None]:
    """Gather host candidates on exactly ``addresses`` (IP literals) inside the block."""
    for a in addresses:
        ipaddress.ip_address(a)  # ValueError names it
    _install()
    token = _ADDRESSES.set(tuple(addresses))
    try:
        yield
    finally:
        _ADDRESSES.reset(token)


def ice_servers(
    urls: Sequence[str], username: str | None = None, credential: str | None = None
) -> RTCConfiguration:
    """A peer connection's configuration with exactly these STUN/TURN ``urls``."""
    servers = [RTCIceServer(u, username=username, credential=credential) for u in urls]
    return RTCConfiguration(iceServers=servers)


_HOST_CANDIDATE: Final = re.compile(
    r"^(a=candidate:\S+ \d+ udp \d+ )(\S+)( \d+ typ host.*)$", re.IGNORECASE | re.MULTILINE
)


def rewrite_candidates(sdp: str, public: str) -> str:
    """``sdp`` with every host candidate's address replaced by ``public`` (1:1 NAT)."""
    return _HOST_CANDIDATE.sub(lambda m: m.group(1) + public + m.group(3), sdp)
