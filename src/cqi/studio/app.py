"""The studio's web application (Starlette): the page, and the JSON API it calls.

``create_app(policy_path, env_id=None)`` loads the policy (the package's validated JSON; never
pickle or code) and returns the ASGI app; ``cqi studio`` serves it with uvicorn.

API (every request body is a JSON object, ``Content-Type: application/json``, at most
:data:`~cqi.studio.validation.MAX_BODY_BYTES`; every refusal is a 4xx ``{"error": "..."}``):

=====================  ====================================================================
``GET /api/state``     the current tree (nodes, layout, boxes, visit shares, text; for a tree
                       above ``MAX_DRAWN_NODES``, or with ``?root=ID``, a window on it: see
                       :mod:`cqi.studio.views`), the edit history, the environment and what it
                       offers, limits and defaults
``POST /api/edit``     ``{"edit": "set_action", "node": 12, "action": "left"}``;
                       ``"set_threshold"`` with ``"threshold"``; ``"replace"`` (the node's
                       subtree becomes one leaf) with ``"action"``; ``"simplify"``
``POST /api/undo``     back one edit; ``POST /api/redo`` forward one
``POST /api/explain``  the path of one observation: ``{"observation": [...]}``, or
                       ``{"node": id}`` (the middle of that node's box), ``{"start_seed": n}``
                       (the environment's start state), ``{"position": [x, y]}`` (RobotNav)
``POST /api/evaluate`` ``{"steps", "epsilon", "seed"}``: ``cqi.evaluate`` of the original and
                       the edited policy on the same seeds (what ``cqi eval`` prints)
``POST /api/episodes`` ``{"seed", "epsilon", "max_steps"}``: an episode of each, animated
``POST /api/action-maps``  RobotNav: where in the world each policy sends the robot
``GET /api/download``  the edited policy's JSON (edits in its metadata), as an attachment
=====================  ====================================================================

Edit, undo, redo and explain take an optional ``"revision"`` (from the state): when the tree has
changed since (another tab), the request is refused rather than applied to other node ids; edit,
undo and redo an optional ``"view"``, the window's root to draw the new state from. Every
handler's work runs in a worker thread, never on the event loop (so the page is served whatever
else runs); evaluations and pictures run one at a time, with capped budgets.
"""

from __future__ import annotations

import functools
import hmac
import ipaddress
import json
import re
import sys
import threading
from collections import OrderedDict
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any
from urllib.parse import urlencode

try:
    from starlette.applications import Starlette
    from starlette.concurrency import run_in_threadpool
    from starlette.datastructures import Headers, QueryParams
    from starlette.exceptions import HTTPException
    from starlette.middleware import Middleware
    from starlette.requests import Request
    from starlette.responses import HTMLResponse, RedirectResponse, Response
    from starlette.routing import Mount, Route
    from starlette.staticfiles import StaticFiles
    from starlette.types import ASGIApp, Message, Receive, Scope, Send
except ImportError as e:  # the optional extra is missing
    raise ImportError(f"the studio needs starlette and uvicorn: pip install 'cqi[studio]' ({e})", name=e.name) from None

import gymnasium as gym
import numpy as np

from cqi.core.walks import Walk, path_to
from cqi.errors import PolicyFormatError
from cqi.policy.io import load_policy
from cqi.policy.tree_policy import TreePolicy
from cqi.studio.environment import StudioEnv, one_line
from cqi.studio.server import IP_LITERALS
from cqi.studio.session import Edit, EditRefused, StudioSession
from cqi.studio.validation import (
    MAX_BODY_BYTES,
    ApiError,
    action_value,
    integer,
    json_body,
    node_value,
    number,
    observation,
    shown,
)
from cqi.studio.views import MAX_DRAWN_NODES, box_centre, box_of, explanation_view, tree_view, walk_of
from cqi.version import __version__

STATIC = Path(__file__).resolve().parent / "static"
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")
TOKEN_COOKIE = "cqi-studio-token-{port}"  # (cookies are shared by every port of a host: one name per studio)

MAX_EVAL_STEPS = 200_000  # per policy and request
MAX_EPISODE_STEPS = 250  # frames of one pictured episode
MAX_SEED = 2**63 - 1
DEFAULTS = {
    "steps": 50_000,
    "epsilon": 0.05,
    "seed": 0,
    "episode_seed": 0,
    "episode_epsilon": 0.0,
    "episode_steps": 200,
}
EVAL_CACHE = 64  # evaluations remembered (they are deterministic)

SECURITY_HEADERS = [
    (
        b"content-security-policy",
        b"default-src 'self'; img-src 'self' data:; style-src 'self'; script-src 'self'; "
        b"connect-src 'self'; object-src 'none'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'",
    ),
    (b"x-content-type-options", b"nosniff"),
    (b"x-frame-options", b"DENY"),
    (b"referrer-policy", b"no-referrer"),
    (b"cross-origin-resource-policy", b"same-origin"),
]


def reply(data: Any, status: int = 200, headers: dict[str, str] | None = None) -> Response:
    """A JSON response (never NaN or infinity: the views give None instead)."""
    body = json.dumps(data, allow_nan=False, separators=(",", ":"))
    return Response(
        body, status, media_type="application/json", headers={"cache-control": "no-store", **(headers or {})}
    )


def error(status: int, message: str) -> Response:
    return reply({"error": message}, status)


Handler = Callable[[Request], Awaitable[Response]]


def api(handler: Handler) -> Handler:
    """A handler whose every failure is a JSON error: the refusals it raises (``ApiError``,
    ``ValueError``) as 4xx with their message, anything else as a one-line 500 (no traceback)."""

    @functools.wraps(handler)
    async def run(request: Request) -> Response:
        try:
            return await handler(request)
        except ApiError as e:
            return error(e.status, e.message)
        except (EditRefused, PolicyFormatError, ValueError, gym.error.Error) as e:
            return error(422, one_line(e))
        except Exception as e:
            print(
                f"cqi studio: internal error in {request.url.path}: {type(e).__name__}: {one_line(e)}", file=sys.stderr
            )
            return error(500, f"internal error ({type(e).__name__}); the studio is still running")

    return run


def host_name(host: str) -> str:
    """The name in a ``Host`` header, without its port (``[::1]:8765`` -> ``::1``)."""
    host = host.strip().lower()
    if host.startswith("["):
        return host[1:].split("]", 1)[0]
    return host.rsplit(":", 1)[0] if host.count(":") == 1 else host


def is_ip_literal(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


def same_token(given: str, token: str) -> bool:
    """Whether ``given`` is the studio's token, compared in constant time."""
    return hmac.compare_digest(given.encode("utf-8", "replace"), token.encode("utf-8"))


class Guard:
    """ASGI middleware: requests only under an allowed ``Host`` name (no DNS rebinding), only
    with the studio's token when it has one, no cross-site requests that change anything,
    bodies refused early when declared too large, and security headers on every response.

    The token (as Jupyter's): ``?token=...`` in the address once, which sets a cookie for this
    studio's port and sends the browser on to the same address without it; or an
    ``Authorization: token ...`` (or ``Bearer ...``) header, for scripts. Compared in constant time.
    """

    def __init__(
        self, app: ASGIApp, allowed_hosts: tuple[str, ...] | None, max_body: int, token: str | None = None
    ) -> None:
        self.app = app
        self.allowed = None if allowed_hosts is None or "*" in allowed_hosts else {h.lower() for h in allowed_hosts}
        self.max_body = max_body
        self.token = token

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = Headers(scope=scope)
        refusal = self.refusal(scope, headers)
        if refusal is not None:
            await refusal(scope, receive, self.secured(send))
            return
        await self.app(scope, receive, self.secured(send))

    def host_allowed(self, host: str) -> bool:
        if self.allowed is None:
            return True
        name = host_name(host)
        return name in self.allowed or (IP_LITERALS in self.allowed and is_ip_literal(name))

    def refusal(self, scope: Scope, headers: Headers) -> Response | None:
        host = headers.get("host", "")
        if not self.host_allowed(host):
            names = ", ".join(sorted("any IP address" if h == IP_LITERALS else h for h in self.allowed or ()))
            return error(400, f"this studio answers only to {names}, not {host[:100]!r} (cqi studio --allow-host NAME)")
        if self.token is not None:
            refused = self.token_refusal(scope, headers)
            if refused is not None:
                return refused
        if scope["method"] not in ("GET", "HEAD"):
            site = headers.get("sec-fetch-site")
            origin = headers.get("origin")
            if site in ("cross-site", "same-site") or (
                origin is not None and re.sub(r"^[a-z]+://", "", origin.lower()) != host.lower()
            ):
                return error(403, "requests from other sites are refused")
        length = headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > self.max_body):
            return error(413, f"the request body is larger than {self.max_body} bytes")
        return None

    def token_refusal(self, scope: Scope, headers: Headers) -> Response | None:
        """None when the request carries the token; a redirect setting the cookie when it came
        in the address; else a 401."""
        assert self.token is not None
        cookie_name = TOKEN_COOKIE.format(port=(scope.get("server") or ("", 0))[1])
        scheme, _, credential = headers.get("authorization", "").partition(" ")
        if scheme.lower() in ("token", "bearer") and same_token(credential.strip(), self.token):
            return None
        cookies = Request(scope).cookies
        if cookie_name in cookies and same_token(cookies[cookie_name], self.token):
            return None
        query = QueryParams(scope.get("query_string", b"").decode("latin-1"))
        if same_token(query.get("token", ""), self.token):
            if scope["method"] not in ("GET", "HEAD"):
                return None
            rest = urlencode([(k, v) for k, v in query.multi_items() if k != "token"])
            path = "/" + str(scope.get("path", "/")).lstrip("/")  # (never "//host": another site)
            response = RedirectResponse(path + (f"?{rest}" if rest else ""), status_code=303)
            response.set_cookie(cookie_name, self.token, httponly=True, samesite="strict", path="/")
            response.headers["cache-control"] = "no-store"
            return response
        return error(
            401,
            "this studio needs its token: open the address cqi studio printed (it ends in ?token=...), "
            "or send the header Authorization: token TOKEN",
        )

    @staticmethod
    def secured(send: Send) -> Send:
        async def sending(message: Message) -> None:
            if message["type"] == "http.response.start":
                message["headers"] = [*message.get("headers", []), *SECURITY_HEADERS]
            await send(message)

        return sending


class Studio:
    """One studio: the editing session, its environment, and the API's handlers."""

    def __init__(self, policy_path: str | Path, env_id: str | None = None) -> None:
        path = Path(policy_path)
        policy = load_policy(path)
        self.session = StudioSession(policy, source_name=path.name)
        self.env = StudioEnv(policy, env_id)
        self.lock = threading.Lock()  # the session
        self.busy = threading.Lock()  # evaluations and pictures, one at a time
        self.evaluations: OrderedDict[tuple[Any, ...], dict[str, Any]] = OrderedDict()
        self.walks: OrderedDict[int, tuple[TreePolicy, Walk]] = OrderedDict()  # by id() of a kept policy
        stem = re.sub(r"[^A-Za-z0-9._-]+", "_", path.stem)[:80] or "policy"
        self.download_name = f"{stem}_edited.json"

    # -- state ----------------------------------------------------------------------------
    def walked(self, policy: TreePolicy) -> Walk:
        """The compiled walk of ``policy`` (depths, parents, subtree sizes), kept for the last few
        policies shown (the walk is linear in the tree; the page asks for it at every change)."""
        key = id(policy)
        if key in self.walks and self.walks[key][0] is policy:
            self.walks.move_to_end(key)
            return self.walks[key][1]
        result = walk_of(policy)
        self.walks[key] = (policy, result)  # (the policy is kept with it, so its id is not reused)
        while len(self.walks) > 4:
            self.walks.popitem(last=False)
        return result

    def box(self, policy: TreePolicy, node: int) -> tuple[np.ndarray, np.ndarray]:
        """The box of states of ``node`` (from the path down to it)."""
        return box_of(policy, path_to(self.walked(policy).parent, node), self.env.low, self.env.high)

    def view_root(self, value: Any) -> int:
        """A node id the page asks the view to start from, checked against the current tree."""
        policy = self.session.current
        if isinstance(value, str):
            value = int(value) if value.strip().isdigit() else value
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < policy.n_nodes:
            raise ApiError(400, f"root must be a node id (0..{policy.n_nodes - 1}), got {shown(value)}")
        return value

    def state(self, root: int = 0) -> dict[str, Any]:
        """What the page shows; the tree drawn from node ``root`` (see :func:`tree_view`)."""
        s, env = self.session, self.env
        current = s.current
        return {
            "revision": s.revision,
            "file": s.source_name,
            "version": __version__,
            "policy": tree_view(current, env.low, env.high, root=root, walked=self.walked(current)),
            "original": {"n_nodes": s.original.n_nodes, "n_leaves": s.original.n_leaves},
            "modified": current != s.original,
            "history": {"entries": s.history(), "can_undo": s.can_undo, "can_redo": s.can_redo, "dropped": s.dropped},
            "env": {
                "id": env.choice.id if env.choice else None,
                "source": env.choice.source if env.choice else None,
                "description": env.describe(),
                "available": env.no_env is None,
                "reason": env.no_env,
                "compiled": env.compiled,
                "episodes": env.no_episodes,
                "action_map": env.no_action_map,
                "robotnav": env.robotnav is not None and env.no_env is None,
                "map_note": (env.robotnav or {}).get("note", ""),
            },
            "limits": {
                "max_steps": MAX_EVAL_STEPS,
                "max_episode_steps": MAX_EPISODE_STEPS,
                "max_seed": MAX_SEED,
                "max_drawn_nodes": MAX_DRAWN_NODES,
            },
            "defaults": DEFAULTS,
            "download_name": self.download_name,
        }

    def check_revision(self, body: dict[str, Any]) -> None:
        if "revision" in body:
            revision = integer(body, "revision", 0, 2**62)
            if revision != self.session.revision:
                raise ApiError(
                    409,
                    f"the tree has changed since this page showed it (revision {revision}, now "
                    f"{self.session.revision}): reload the page to see the current tree",
                )

    def locked(self, work: Callable[[], Response]) -> Callable[[], Response]:
        def run() -> Response:
            with self.lock:
                return work()

        return run

    def kept_root(self, body: dict[str, Any], n_nodes_before: int) -> int:
        """The view's root after a change: the one the page showed (``"view"``), while the tree
        keeps its node ids (its size is unchanged); else the root of the tree."""
        if "view" not in body or self.session.current.n_nodes != n_nodes_before:
            return 0
        try:
            return self.view_root(body["view"])
        except ApiError:
            return 0

    # -- handlers: the work runs in worker threads, so that the event loop (and GET /) is never
    # held up by a large tree; the session lock keeps one change at a time.
    async def get_state(self, request: Request) -> Response:
        def work() -> Response:
            root = self.view_root(request.query_params["root"]) if "root" in request.query_params else 0
            return reply(self.state(root))

        return await run_in_threadpool(self.locked(work))

    async def edit(self, request: Request) -> Response:
        body = await json_body(request, ("edit", "node", "action", "threshold", "revision", "view"))
        kind = body.get("edit")
        fields = {
            "set_action": ("node", "action"),
            "set_threshold": ("node", "threshold"),
            "replace": ("node", "action"),
            "simplify": (),
        }
        if not isinstance(kind, str) or kind not in fields:
            got = "nothing" if kind is None else shown(kind)
            raise ApiError(400, f"edit must be one of {', '.join(fields)}, got {got}")
        extra = sorted(set(body) - {"edit", "revision", "view", *fields[kind]})
        if extra:
            raise ApiError(400, f"{kind} takes {', '.join(fields[kind]) or 'no other field'}, not {extra[0]}")
        node = node_value(body) if "node" in fields[kind] else None
        if kind == "set_threshold":
            value: Any = number(body, "threshold")
        elif kind == "simplify":
            value = None
        else:
            value = action_value(body)

        def work() -> Response:
            self.check_revision(body)
            before = self.session.current.n_nodes
            try:
                message = self.session.apply(Edit(kind, node, value))
            except EditRefused as e:
                raise ApiError(422, str(e)) from None
            warning = self.threshold_warning(node) if kind == "set_threshold" else None
            state = self.state(self.kept_root(body, before))
            return reply({"message": message, "warning": warning, "state": state})

        return await run_in_threadpool(self.locked(work))

    def threshold_warning(self, node: int | None) -> str | None:
        """After moving a threshold: which side of the branch no state can reach any more."""
        policy = self.session.current
        if node is None or not 0 <= node < policy.n_nodes or policy.feature[node] < 0:
            return None
        low, high = self.box(policy, node)
        f, t = int(policy.feature[node]), float(policy.threshold[node])
        side = "left (true)" if t <= low[f] else "right (false)" if t >= high[f] else None
        if side is None:
            return None
        return (
            f"no state reaches the {side} side of branch {node} any more: {policy.feature_names[f]} lies in "
            f"[{low[f]:.6g}, {high[f]:.6g}) there. Simplify removes that side."
        )

    async def undo(self, request: Request) -> Response:
        return await self._step(request, back=True)

    async def redo(self, request: Request) -> Response:
        return await self._step(request, back=False)

    async def _step(self, request: Request, back: bool) -> Response:
        body = await json_body(request, ("revision", "view"))

        def work() -> Response:
            self.check_revision(body)
            before = self.session.current.n_nodes
            try:
                label = self.session.undo() if back else self.session.redo()
            except EditRefused as e:
                raise ApiError(409, str(e)) from None
            message = ("undid: " if back else "redid: ") + label
            return reply({"message": message, "state": self.state(self.kept_root(body, before))})

        return await run_in_threadpool(self.locked(work))

    async def explain(self, request: Request) -> Response:
        body = await json_body(request, ("observation", "node", "start_seed", "position", "revision"))
        sources = [k for k in ("observation", "node", "start_seed", "position") if k in body]
        if len(sources) != 1:
            raise ApiError(400, "give one of observation (a list of numbers), node, start_seed or position [x, y]")
        source = sources[0]
        with self.lock:
            self.check_revision(body)
            policy = self.session.current
        return await run_in_threadpool(lambda: self.explained(policy, body, source))

    def explained(self, policy: TreePolicy, body: dict[str, Any], source: str) -> Response:
        if source == "observation":
            obs = np.array(observation(body, policy.n_features), dtype=np.float64)
            said = "the observation given"
        elif source == "node":
            node = policy.node_id(node_value(body))
            with self.lock:
                low, high = self.box(policy, node)
            centre = box_centre(low, high)
            if centre is None:
                raise ApiError(422, f"no state reaches node {node}: its box is empty (simplify removes it)")
            obs, said = centre, f"the middle of node {node}'s box"
        elif source == "start_seed":
            self.require(self.env.no_env)
            seed = integer(body, "start_seed", 0, MAX_SEED)
            obs, said = self.env.start_state(seed), f"the start state of seed {seed}"
        else:
            self.require(self.env.no_action_map)
            x, y = observation(body, 2, "position")
            obs, said = self.env.observation_at(x, y), f"the robot at ({x:g}, {y:g})"
        return reply({**explanation_view(policy, obs), "source": said})

    @staticmethod
    def require(reason: str | None) -> None:
        if reason is not None:
            raise ApiError(409, f"not available: {reason}")

    def policies(self) -> tuple[TreePolicy, TreePolicy, int]:
        with self.lock:
            return self.session.original, self.session.current, self.session.revision

    async def heavy(self, work: Callable[[], dict[str, Any]]) -> dict[str, Any]:
        """Run ``work`` in a worker thread, one such job at a time (a second one is refused)."""
        if not self.busy.acquire(blocking=False):
            raise ApiError(429, "another evaluation or picture is being made; try again when it is done")
        try:
            return await run_in_threadpool(work)
        finally:
            self.busy.release()

    async def evaluate(self, request: Request) -> Response:
        body = await json_body(request, ("steps", "epsilon", "seed"))
        self.require(self.env.no_env)
        steps = integer(body, "steps", 1, MAX_EVAL_STEPS, DEFAULTS["steps"])
        epsilon = number(body, "epsilon", 0.0, 1.0, DEFAULTS["epsilon"])
        seed = integer(body, "seed", 0, MAX_SEED, DEFAULTS["seed"])
        original, edited, revision = self.policies()

        def work() -> dict[str, Any]:
            return {
                name: self.evaluation(p, steps, epsilon, seed)
                for name, p in (("original", original), ("edited", edited))
            }

        results = await self.heavy(work)
        settings = {"steps": steps, "epsilon": epsilon, "seed": seed, "env": self.env.describe()}
        return reply({**results, "settings": settings, "compiled": self.env.compiled, "revision": revision})

    def evaluation(self, policy: TreePolicy, steps: int, epsilon: float, seed: int) -> dict[str, Any]:
        key = (policy.digest(), steps, epsilon, seed)
        if key in self.evaluations:
            self.evaluations.move_to_end(key)
            return self.evaluations[key]
        result = self.env.evaluate(policy, steps, epsilon, seed)
        self.evaluations[key] = result
        while len(self.evaluations) > EVAL_CACHE:
            self.evaluations.popitem(last=False)
        return result

    async def episodes(self, request: Request) -> Response:
        body = await json_body(request, ("seed", "epsilon", "max_steps"))
        self.require(self.env.no_episodes)
        seed = integer(body, "seed", 0, MAX_SEED, DEFAULTS["episode_seed"])
        epsilon = number(body, "epsilon", 0.0, 1.0, DEFAULTS["episode_epsilon"])
        max_steps = integer(body, "max_steps", 1, MAX_EPISODE_STEPS, DEFAULTS["episode_steps"])
        original, edited, revision = self.policies()

        def work() -> dict[str, Any]:
            return {
                name: self.env.episode(p, seed, epsilon, max_steps)
                for name, p in (("original", original), ("edited", edited))
            }

        results = await self.heavy(work)
        settings = {"seed": seed, "epsilon": epsilon, "max_steps": max_steps}
        return reply({**results, "settings": settings, "revision": revision})

    async def action_maps(self, request: Request) -> Response:
        await json_body(request, ())
        self.require(self.env.no_action_map)
        original, edited, revision = self.policies()
        results = await self.heavy(lambda: self.env.action_maps(original, edited))
        return reply({**results, "revision": revision})

    async def download(self, request: Request) -> Response:
        def work() -> str:
            with self.lock:
                policy = self.session.download()
            return json.dumps(policy.to_dict(), indent=1) + "\n"

        text = await run_in_threadpool(work)
        return Response(
            text,
            media_type="application/json",
            headers={
                "content-disposition": f'attachment; filename="{self.download_name}"',
                "cache-control": "no-store",
            },
        )

    async def index(self, request: Request) -> Response:
        return HTMLResponse((STATIC / "index.html").read_text(encoding="utf-8"), headers={"cache-control": "no-store"})


def both(original: TreePolicy, edited: TreePolicy) -> tuple[tuple[str, TreePolicy], ...]:
    return (("original", original), ("edited", edited))


async def http_error(request: Request, exc: Exception) -> Response:
    """Starlette's own refusals (no such page, wrong method) as JSON errors."""
    status = getattr(exc, "status_code", 500)
    if status == 404:
        return error(404, f"no such page: {request.url.path}")
    if status == 405:
        return error(405, f"{request.method} is not allowed on {request.url.path}")
    return error(status, str(getattr(exc, "detail", "")) or "refused")


def create_app(
    policy_path: str | Path,
    env_id: str | None = None,
    *,
    allowed_hosts: tuple[str, ...] | None = LOOPBACK_HOSTS,
    token: str | None = None,
) -> Starlette:
    """The studio for the policy file ``policy_path`` (validated JSON), on the environment
    ``env_id`` or else the one the policy records. ``allowed_hosts``: the host names requests
    may address (default: this machine's loopback names; :data:`IP_LITERALS` among them: any IP
    address; ``("*",)`` or None: any name). ``token``: when given, every request must carry it
    (see :class:`Guard`; ``cqi studio`` makes one whenever it listens beyond loopback). Raises
    ``PolicyFormatError`` for a malformed file and ``ValueError`` for an unknown environment."""
    if token is not None and (not isinstance(token, str) or len(token) < 16 or not token.isascii()):
        raise ValueError("token must be a string of at least 16 ASCII characters (secrets.token_urlsafe() makes one)")
    studio = Studio(policy_path, env_id)
    routes = [
        Route("/", api(studio.index), methods=["GET"]),
        Route("/api/state", api(studio.get_state), methods=["GET"]),
        Route("/api/edit", api(studio.edit), methods=["POST"]),
        Route("/api/undo", api(studio.undo), methods=["POST"]),
        Route("/api/redo", api(studio.redo), methods=["POST"]),
        Route("/api/explain", api(studio.explain), methods=["POST"]),
        Route("/api/evaluate", api(studio.evaluate), methods=["POST"]),
        Route("/api/episodes", api(studio.episodes), methods=["POST"]),
        Route("/api/action-maps", api(studio.action_maps), methods=["POST"]),
        Route("/api/download", api(studio.download), methods=["GET"]),
        Mount("/static", StaticFiles(directory=STATIC), name="static"),
    ]
    app = Starlette(
        routes=routes,
        exception_handlers={HTTPException: http_error},
        middleware=[Middleware(Guard, allowed_hosts=allowed_hosts, max_body=MAX_BODY_BYTES, token=token)],
    )
    app.state.studio = studio
    return app
