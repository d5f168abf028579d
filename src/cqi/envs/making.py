"""Making the environment a policy was trained on: given by id, or recorded in the policy's
metadata (``metadata["env"]``: id, ``make`` arguments, ``max_episode_steps``).

A policy file is data, so what it records never makes cqi import anything. Gymnasium imports the
module named before a ``:`` in an id (``gymnasium.make("module:Env-v0")``), and an environment's
constructor may import what its arguments name (an entry point, a wrapper, another environment's
``module:id``). So a recorded environment is used only when its id is already registered and has
no ``module:`` part, and when no ``make`` argument could name code (see :func:`recorded_env`);
otherwise the error says how to give it on the command line (``--env module:ID``), where the
user, not the file, decides what is imported. An id given by the user (``--env``,
``EnvChoice(id)`` in Python) is passed to Gymnasium as it is.
"""

from __future__ import annotations

import importlib
import re
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym

RECORDED = "recorded in the policy"
# ``gymnasium.make``'s own arguments: the command chooses them, a file never does.
MAKE_ARGUMENTS = ("render_mode", "max_episode_steps", "disable_env_checker")
# Names of arguments that mean code to import (Gymnasium's EnvSpec fields, wrapper lists).
CODE_ARGUMENTS = ("entry_point", "vector_entry_point", "additional_wrappers", "wrappers")
# The shape of an import reference: a dotted module name, then ``:`` (``module.sub:Name``).
IMPORT_REFERENCE = re.compile(r"\s*[A-Za-z_][\w.]*\s*:")


@dataclass(frozen=True)
class EnvChoice:
    """An environment to make: a registered id with ``make`` arguments, and where it came from."""

    id: str
    kwargs: dict[str, Any] = field(default_factory=dict)
    max_episode_steps: int | None = None
    source: str = "--env"

    def make(self, max_episode_steps: int = 0, render_mode: str | None = None) -> gym.Env:
        kwargs = dict(self.kwargs)
        steps = max_episode_steps or self.max_episode_steps
        if steps:
            kwargs["max_episode_steps"] = steps
        if render_mode is not None:
            kwargs["render_mode"] = render_mode
        try:
            return gym.make(self.id, **kwargs)
        except gym.error.Error as e:
            raise ValueError(f"cannot make environment {self.id!r} ({self.source}): {e}") from None
        except TypeError as e:  # make arguments the environment does not take
            raise ValueError(f"cannot make environment {self.id!r} with {kwargs} ({self.source}): {e}") from None


def env_spec(env_id: str) -> gym.envs.registration.EnvSpec:
    """The registration of ``env_id``, also in the ``module:ID`` form ``gymnasium.make`` takes
    (the module imported first, as make does; ``gymnasium.spec`` alone knows only ``ID``)."""
    module, colon, name = env_id.partition(":")
    if colon:
        importlib.import_module(module)
    return gym.spec(name if colon else env_id)


def recorded_env(metadata: dict[str, Any]) -> EnvChoice | None:
    """The environment a policy records it was trained on (``metadata["env"]``), or None when it
    records none. ``ValueError`` (saying to give ``--env``) when the record could make cqi import
    code: an id that is not registered with Gymnasium or that names a module (``module:ID``), or
    ``make`` arguments that name code or that ``gymnasium.make`` reads itself."""
    env = metadata.get("env") if isinstance(metadata, dict) else None
    if not (isinstance(env, dict) and isinstance(env.get("id"), str)):
        return None
    env_id = env["id"]
    check_recorded_id(env_id)
    kwargs = env.get("kwargs") if isinstance(env.get("kwargs"), dict) else {}
    check_recorded_kwargs(env_id, kwargs)
    steps = env.get("max_episode_steps")
    steps = steps if isinstance(steps, int) and not isinstance(steps, bool) and steps > 0 else None
    return EnvChoice(env_id, dict(kwargs), steps, source=RECORDED)


def quoted(text: str, limit: int = 80) -> str:
    """A string from a file as a message quotes it: ``repr`` (control characters escaped), cut."""
    return repr(text) if len(text) <= limit else repr(text[:limit]) + "..."


def check_recorded_id(env_id: str) -> None:
    """Refuse a recorded id that Gymnasium would import a module for, or that is not registered
    (making it would need the module that registers it, which a file may not name)."""
    if ":" in env_id:
        module = env_id.split(":", 1)[0]
        raise ValueError(
            f"the environment recorded in the policy, {quoted(env_id)}, names a module to import "
            f"({quoted(module)}); a policy file never makes cqi import code. If you trust that module, "
            f"give the environment yourself: --env {env_id}"
        )
    if env_id not in gym.registry:
        raise ValueError(
            f"the environment recorded in the policy, {quoted(env_id)}, is not registered with Gymnasium, and a "
            "policy file never makes cqi import the code that would register it: give --env MODULE:ID, naming "
            f"the module that registers it (for example --env my_package.envs:{env_id}), or --env with another "
            "registered id"
        )


def check_recorded_kwargs(env_id: str, kwargs: dict[str, Any]) -> None:
    """Refuse recorded ``make`` arguments that ``gymnasium.make`` reads itself, or that name code
    for the environment's constructor to import (an entry point or wrapper argument, or any
    string shaped ``module:name``, at any depth)."""
    fix = f"give --env {env_id} to make it with its registered arguments"
    for key in kwargs:
        if key in MAKE_ARGUMENTS:
            raise ValueError(
                f"the policy records {quoted(key)} among the make arguments of {env_id}; the command chooses "
                f"gymnasium.make's own arguments, a file does not: {fix}"
            )
        if key in CODE_ARGUMENTS:
            raise ValueError(
                f"the policy records the make argument {quoted(key)} for {env_id}, which names code to import; "
                f"a policy file never makes cqi import code: {fix}"
            )
    stack: list[tuple[str, Any]] = [(key, value) for key, value in kwargs.items()]
    while stack:
        where, value = stack.pop()
        if isinstance(value, str) and IMPORT_REFERENCE.match(value):
            raise ValueError(
                f"the policy records the make argument {quoted(where)} = {quoted(value)} for {env_id}, shaped like "
                f"a module to import (module:name); a policy file never makes cqi import code: {fix}"
            )
        if isinstance(value, dict):
            stack += [(f"{where}.{k}", v) for k, v in value.items()]
        elif isinstance(value, list):
            stack += [(f"{where}[{i}]", v) for i, v in enumerate(value)]


def choose_env(given: str | None, metadata: dict[str, Any] | None, *, fallback: str | None = None) -> EnvChoice:
    """``--env`` when given, else the policy's recorded environment (checked by
    :func:`recorded_env`), else ``fallback``."""
    if given is not None:
        return EnvChoice(given)
    recorded = recorded_env(metadata or {})
    if recorded is not None:
        return recorded
    if fallback is not None:
        return EnvChoice(fallback, source="the default")
    raise ValueError("the policy does not record its environment; give --env ID (for example --env CartPole-v1)")
