"""``cqi studio``: read, question and edit a saved policy in the browser (:mod:`cqi.studio`).

Registered on the ``cqi`` command by ``add_commands``. Mistakes (a malformed policy file, an
unknown environment, a port in use, the ``studio`` extra missing) are one line on stderr with
exit code 2, through ``cqi.cli.main``; Ctrl-C stops the server (``cqi: interrupted``, 130).
"""

from __future__ import annotations

import argparse
import secrets
import socket
import sys
from typing import Any

from cqi.cli.basics import UsageError

STUDIO_EPILOG = """\
The page shows the tree (click a node for its test, box of states, Q values and visits), explains
the decision in any observation, edits (set a leaf's action, move a threshold, replace a subtree
by a leaf, simplify; undo and redo), evaluates the original and the edited policy on the same
seeds, and downloads the edited policy as JSON (loadable by cqi eval).

It listens on 127.0.0.1 (this machine only) unless --host says otherwise. Beyond this machine it
asks for a token: a random one, printed in the address (open it once; the browser keeps it in a
cookie; scripts send the header Authorization: token TOKEN). In every mode it answers only to its
own host names (and IP addresses when it listens on every interface); --allow-host adds one, for
example the name of a proxy in front of it.

examples:
  cqi studio run/policy.json
  cqi studio cartpole.json --env CartPole-v1 --port 8800
"""


def port_number(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a port number (0..65535), got {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"must be in 0..65535 (0: any free port), got {value}")
    return value


def add_commands(subparsers: Any) -> None:
    """Register ``studio`` on the ``cqi`` command's subparsers."""
    studio = subparsers.add_parser(
        "studio",
        help="read, explain, edit and evaluate a policy in the browser",
        description="Start the policy studio, a local web page for one policy file, and print its URL.",
        epilog=STUDIO_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    studio.add_argument("policy_file", metavar="POLICY.json", help="policy file (JSON)")
    studio.add_argument(
        "--env", default=None, help="Gymnasium environment id (default: the one the policy records it was trained on)"
    )
    studio.add_argument("--port", type=port_number, default=8765, help="port (default: 8765; 0: any free port)")
    studio.add_argument(
        "--host", default="127.0.0.1", help="address to listen on (default: 127.0.0.1, this machine only)"
    )
    studio.add_argument(
        "--allow-host",
        action="append",
        default=[],
        metavar="NAME",
        help="also answer to this host name (a DNS name or proxy that reaches the studio); repeatable",
    )
    studio.set_defaults(run=cmd_studio)


def cmd_studio(args: argparse.Namespace) -> int:
    try:
        from cqi.studio import create_app
        from cqi.studio.server import (
            BindError,
            allowed_hosts,
            bind,
            is_every_interface,
            is_loopback,
            resolve,
            serve,
            url_of,
        )
    except ImportError as e:
        message = (
            str(e) if "cqi[studio]" in str(e) else f"cqi studio needs the studio extra: pip install 'cqi[studio]' ({e})"
        )
        raise ImportError(message) from None
    if not args.host.strip():
        raise UsageError("--host must name an address, for example --host 127.0.0.1")
    for name in args.allow_host:
        if not name.strip() or any(ch in name for ch in "/ ,"):
            raise UsageError(f"--allow-host takes a host name (for example --allow-host studio.lan), got {name!r}")
    try:
        resolve(args.host, args.port)  # (a --host that names no address is said before the policy is loaded)
        token = None if is_loopback(args.host) else secrets.token_urlsafe(32)
        hosts = allowed_hosts(args.host, args.allow_host)
        app = create_app(args.policy_file, args.env, allowed_hosts=hosts, token=token)
        sock = bind(args.host, args.port)
    except BindError as e:
        if e.flag == "--host":
            hint = "; give an address of this machine (127.0.0.1: this machine only, 0.0.0.0: every interface)"
        else:
            hint = "; give another --port (0: any free port)" if args.port else ""
        raise UsageError(f"{e}{hint}") from None
    url = url_of(sock)
    if token is not None:
        url += f"?token={token}"
        print(
            f"cqi studio: warning: listening on {args.host}, not only on this machine: anyone who has this address "
            "with its token can read, edit and evaluate the policy; share it only with whom you trust",
            file=sys.stderr,
            flush=True,
        )
    studio = app.state.studio
    print(f"cqi studio: {args.policy_file} on {studio.env.describe()}: open {url}  (Ctrl-C to stop)", flush=True)
    if token is not None and is_every_interface(args.host):
        print(f"cqi studio: from another machine: {url.replace('127.0.0.1', socket.gethostname(), 1)}", flush=True)
    if studio.env.no_env is not None:
        print(f"cqi studio: no evaluation: {studio.env.no_env}", file=sys.stderr, flush=True)
    try:
        serve(app, sock)
    finally:
        sock.close()
    return 0
