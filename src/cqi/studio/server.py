"""Serving the studio with uvicorn on a socket bound before the server starts (so that a port
in use is a clear error, and port 0 picks a free one whose URL can be printed)."""

from __future__ import annotations

import errno
import ipaddress
import socket
from collections.abc import Iterable
from typing import Any

LOOPBACK_NAMES = ("localhost",)
IP_LITERALS = "(any ip address)"  # among allowed host names: any Host written as an IP address


def is_loopback(host: str) -> bool:
    """Whether ``host`` names this machine only (127.0.0.0/8, ::1, localhost)."""
    if host.lower() in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def is_every_interface(host: str) -> bool:
    return host.strip().strip("[]") in ("0.0.0.0", "::", "")


def allowed_hosts(host: str, extra: Iterable[str] = ()) -> tuple[str, ...]:
    """The ``Host`` names the studio answers to when bound to ``host``: the loopback names,
    ``host`` itself and the ``extra`` names (``--allow-host``). Bound to every interface
    (``0.0.0.0``, ``::``): also this machine's host names and any IP address. A DNS name
    outside these is refused in every mode, so that a page of another site whose name is made to
    point at this machine (DNS rebinding) cannot talk to the studio; an address written as an IP
    has no name to rebind."""
    names = ["127.0.0.1", "localhost", "::1"]
    if is_every_interface(host):
        names += [socket.gethostname().lower(), socket.getfqdn().lower(), IP_LITERALS]
    else:
        names.append(host.strip().strip("[]").lower())
    names += [name.strip().strip("[]").lower() for name in extra]
    return tuple(dict.fromkeys(name for name in names if name))


class BindError(OSError):
    """The studio cannot listen; ``flag`` is the option to change (``--host`` or ``--port``)."""

    def __init__(self, message: str, flag: str) -> None:
        super().__init__(message)
        self.flag = flag


# Failures of bind() that mean the address is wrong, not the port.
HOST_ERRNOS = {errno.EADDRNOTAVAIL, getattr(errno, "EAFNOSUPPORT", -1)}


def resolve(host: str, port: int) -> tuple[Any, ...]:
    """The first address ``host:port`` resolves to (``getaddrinfo``); :class:`BindError` naming
    ``--host`` when it names none."""
    try:
        return socket.getaddrinfo(host.strip("[]"), port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)[0]
    except (OSError, UnicodeError) as e:  # socket.gaierror: no such name
        reason = getattr(e, "strerror", None) or str(e)
        raise BindError(f"--host {host}: not an address of this machine ({reason})", "--host") from None


def bind(host: str, port: int) -> socket.socket:
    """A listening TCP socket on ``host:port`` (port 0: a free one). :class:`BindError` naming
    the option at fault (``--host`` for a name that does not resolve or an address that is not
    this machine's, else ``--port``) if it cannot."""
    family, kind, proto, _, address = resolve(host, port)
    sock = socket.socket(family, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(address)
        sock.listen(64)
        sock.set_inheritable(True)
    except OSError as e:
        sock.close()
        reason = e.strerror or str(e)
        if e.errno in HOST_ERRNOS:
            raise BindError(f"--host {host}: not an address of this machine ({reason})", "--host") from None
        raise BindError(f"cannot listen on {host}:{port} ({reason})", "--port") from None
    return sock


def url_of(sock: socket.socket) -> str:
    """The page's address for a bound socket."""
    host, port = sock.getsockname()[:2]
    if host in ("0.0.0.0", "::"):
        host = "127.0.0.1"
    return f"http://[{host}]:{port}/" if ":" in host else f"http://{host}:{port}/"


def serve(app: Any, sock: socket.socket) -> None:
    """Run ``app`` on ``sock`` until interrupted (Ctrl-C stops it, then raises
    ``KeyboardInterrupt`` as uvicorn re-raises the signal it caught)."""
    try:
        import uvicorn
    except ImportError:
        raise ImportError("the studio needs uvicorn: pip install 'cqi[studio]'") from None
    config = uvicorn.Config(
        app,
        log_level="warning",
        access_log=False,
        lifespan="off",
        timeout_graceful_shutdown=2,
        limit_concurrency=64,
        server_header=False,
    )
    uvicorn.Server(config).run(sockets=[sock])
