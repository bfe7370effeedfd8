"""Listening sockets for the monitoring endpoints (live view, metrics).

One place binds them so both give the same start-up error for a port in use (naming the
config key, not a traceback) and both log when they listen beyond loopback.
"""

from __future__ import annotations

import errno
import ipaddress
import socket

import structlog

log = structlog.get_logger()


class ListenError(Exception):
    """A listener that cannot start: names the config key and what is wrong."""


def is_loopback(host: str) -> bool:
    """True for 127.0.0.0/8, ::1 and `localhost`; a name or wildcard is not loopback."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def listen(host: str, port: int, section: str, backlog: int) -> socket.socket:
    """A bound, listening TCP socket for `[section]` host/port.

    Raises ListenError naming `section.port` (in use, not permitted) or `section.host`
    (not an address of this machine). Binding beyond loopback is logged, since it shows
    the cell's data to the network.
    """
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM,
                                   flags=socket.AI_PASSIVE)
    except socket.gaierror as err:
        raise ListenError(f"{section}.host {host!r}: cannot resolve ({err.strerror})") from None
    family, kind, proto, _, address = infos[0]
    sock = socket.socket(family, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(address)
        sock.listen(backlog)
    except OSError as err:
        sock.close()
        if err.errno == errno.EADDRINUSE:
            raise ListenError(f"{section}.port {port}: already in use on {host} (another "
                              "cellctl, or another program; choose a free port)") from None
        if err.errno == errno.EADDRNOTAVAIL:
            raise ListenError(f"{section}.host {host!r}: not an address of this machine") from None
        if err.errno == errno.EACCES:
            raise ListenError(f"{section}.port {port}: not permitted (ports below 1024 "
                              "need privileges cellctl does not have)") from None
        raise ListenError(f"{section}.host/port {host}:{port}: {err.strerror}") from None
    sock.setblocking(False)
    bound = sock.getsockname()[1]
    if is_loopback(host):
        log.info("listening", endpoint=section, host=host, port=bound)
    else:
        log.warning("listening_beyond_loopback",
                    endpoint=section, host=host, port=bound, key=f"{section}.host")
    return sock
