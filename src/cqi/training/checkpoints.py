"""A learner's whole state in one versioned, validated, pickle-free file.

``agent.save(path)`` writes a zip archive holding ``learner.json`` (format, version, algorithm,
hyperparameters, seed, spaces' sizes, names, generator states) and ``.npy`` arrays (the two state
buffers, the observation bounds, the unused exploration draws). ``cqi.load_learner(path)`` (or
``cqi.CQI.load`` / ``cqi.Pyeatt.load``) rebuilds the learner so that training resumes exactly:
``learn(n1); save; load; learn(n2)`` gives the tree of ``learn(n1); learn(n2)``. Saving is
atomic (:func:`cqi.files.atomic_output`): an interrupted save leaves the earlier file as it was.

Loading trusts nothing: every array is read with ``allow_pickle=False`` and checked against the
layout a fresh learner with the saved hyperparameters would have, every index the compiled
kernels follow is checked to be in range, and every value they compute with to be finite.
Anything wrong raises :class:`cqi.PolicyFormatError` naming it.

Nor does loading trust the file's claims about sizes:

* ``max_bytes`` (default :data:`DEFAULT_MAX_BYTES`, 1 GiB; ``cqi.load_learner(path,
  max_bytes=...)``, ``CQI.load(path, max_bytes=...)``) caps the bytes the file's contents may
  take once read: ``learner.json`` and every array, each counted from its ``.npy`` header before
  anything is allocated. The learner the saved settings describe must have buffers of exactly
  the declared sizes, so the cap also bounds the buffers the load builds (a learner of
  ``max_nodes=2,000,000`` on RobotNav needs 1.55 GB: pass ``max_bytes=2 * 2**30`` to load it).
  The file itself must not be larger than ``max_bytes`` either;
* only a regular file is opened (no FIFO, device or folder; see :func:`cqi.policy.io.open_regular`);
* the zip's directory may list at most :data:`MAX_MEMBERS` entries in :data:`MAX_DIRECTORY_BYTES`
  (a learner file has six), members must be stored or deflated, each name must appear once;
* every member is read as a stream, never trusting the sizes the zip declares: ``learner.json``
  is refused once it passes 1 MiB, an array once it passes what its header declares, so a
  member that inflates without end costs at most its cap plus one read;
* every ``.npy`` header (read with at most 10,000 bytes of text) must declare a one-dimensional
  array of the one dtype its place allows (float64 buffers, int64 buffers, float32 or float64
  bounds, float64 draws) before the array is allocated; the data is then read straight into
  it, and must end exactly where the header says.

What a load can still allocate before refusing a file whose settings disagree with its arrays
is one fresh learner built from those settings (whose tree part is checked against the arrays'
declared sizes first); each learner class refuses settings needing more than 4 GiB.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import os
import struct
import tokenize
import zipfile
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from numpy.lib import format as npy

from cqi.core.tree import (
    DYNAMIC_INTS,
    FLOAT_HEADER,
    I_LAST_ACTION,
    I_LAST_LEAF,
    I_MAX_NODES,
    I_N_NODES,
    I_N_SLOTS,
    I_NEXT_LEAF,
    I_STEPS,
    INT_HEADER,
    MAX_VALUE,
    TREE,
    header,
    leaves_in,
    tree_views,
)
from cqi.errors import PolicyFormatError
from cqi.files import atomic_output
from cqi.policy.format import action_set_of, check_header, shown
from cqi.policy.io import check_max_bytes, open_regular, parse_json
from cqi.policy.tree_policy import TreePolicy

if TYPE_CHECKING:
    from cqi.learners.base import TreeLearner

FORMAT = "cqi.learner"
VERSION = 1
ARRAYS = ("fb", "ib", "low", "high", "uniforms")
MEMBERS = ("learner.json", *(f"{name}.npy" for name in ARRAYS))

DEFAULT_MAX_BYTES = 2**30
MAX_JSON_BYTES = 2**20
MAX_BOUNDS_BYTES = 8 * 100_000  # low.npy and high.npy: up to 100,000 float64 features
MAX_UNIFORMS = 4096  # saved exploration draws (a learner keeps at most one block of 256)
MAX_MEMBERS = 16
MAX_DIRECTORY_BYTES = 16 * 2**10
NPY_HEADER_TEXT = 10_000  # numpy's own default limit on the text of a header
CHUNK = 2**20


def save_learner(agent: TreeLearner, path: str | os.PathLike[str]) -> Path:
    """Write ``agent`` to ``path`` (see the module docstring), atomically."""
    out = Path(path)
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "algorithm": agent.algorithm,
        "config": dataclasses.asdict(agent.config),
        "seed": agent.seed,
        "n_actions": agent.n_actions,
        "observation_dtype": str(agent.observation_space.dtype),
        "feature_names": agent.feature_names,
        "action_names": agent.action_names,
        "names_given": list(agent._named),
        "rng": agent._rng.bit_generator.state,
        "env_seed_rng": agent._env_seeds.bit_generator.state,
        "predict_rng": agent._predict_rng.bit_generator.state,
        "next_uniform": agent._next_uniform,
        "env": agent.env_record,
    }
    if agent.action_set is not None:  # a Box action space: the actions the leaves choose among
        meta["action_set"] = agent.action_set.to_dict()
    arrays = {
        "fb": agent._fb,
        "ib": agent._ib,
        "low": np.asarray(agent.observation_space.low),
        "high": np.asarray(agent.observation_space.high),
        "uniforms": np.asarray(agent._uniforms, dtype=np.float64),
    }
    with atomic_output(out, "wb") as handle, zipfile.ZipFile(handle, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("learner.json", json.dumps(meta, indent=1))
        for name, array in arrays.items():
            buffer = io.BytesIO()
            np.save(buffer, array, allow_pickle=False)
            archive.writestr(f"{name}.npy", buffer.getvalue())
    return out


class _Budget:
    """The bytes a load may still allocate for the file's contents."""

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max_bytes
        self.left = max_bytes

    def take(self, n: int, what: str) -> None:
        if n > self.left:
            raise PolicyFormatError(
                f"{what} would take {n} bytes, more than the {self.left} left of max_bytes={self.max_bytes}; "
                "if the file is trusted, load it with a larger max_bytes (cqi.load_learner(path, max_bytes=...))"
            )
        self.left -= n


class _Capped:
    """A stream that refuses to give more than ``cap`` bytes in all (reading at most one more)."""

    def __init__(self, stream: IO[bytes], cap: int, what: str) -> None:
        self.stream, self.left, self.what = stream, cap, what

    def read(self, n: int | None = -1) -> bytes:
        want = self.left + 1 if n is None or n < 0 else min(n, self.left + 1)
        data = self.stream.read(want)
        self.left -= len(data)
        if self.left < 0:
            raise PolicyFormatError(f"{self.what} is too long")
        return data


def _directory_size(handle: IO[bytes]) -> tuple[int, int] | None:
    """(entries, bytes) of the zip's central directory, from its end records, found as
    ``zipfile`` finds them (None if there is none: ``zipfile`` then refuses the file)."""
    size = handle.seek(0, os.SEEK_END)
    start = max(size - 22 - 0xFFFF, 0)
    handle.seek(start)
    tail = handle.read()
    if len(tail) >= 22 and tail[-22:-18] == b"PK\x05\x06" and tail[-2:] == b"\0\0":
        at = len(tail) - 22
    else:
        at = tail.rfind(b"PK\x05\x06")
        if at < 0 or len(tail) - at < 22:
            return None
    entries, directory = struct.unpack("<HI", tail[at + 10 : at + 16])
    locator = start + at - 20
    if locator >= 56:
        handle.seek(locator)
        if handle.read(4) == b"PK\x06\x07":
            handle.seek(locator - 56)
            record = handle.read(56)
            if len(record) == 56 and record[:4] == b"PK\x06\x06":
                entries, directory = struct.unpack("<QQ", record[32:48])
    return entries, directory


def _open_archive(handle: IO[bytes], path: Any) -> zipfile.ZipFile:
    try:
        sizes = _directory_size(handle)
        if sizes is not None and (sizes[0] > MAX_MEMBERS or sizes[1] > MAX_DIRECTORY_BYTES):
            raise PolicyFormatError(
                f"cannot read learner file {path}: its zip directory lists {sizes[0]} entries in {sizes[1]} bytes "
                f"(a learner file has {len(MEMBERS)})"
            )
        handle.seek(0)
        archive = zipfile.ZipFile(handle)
    except PolicyFormatError:
        raise
    except (OSError, zipfile.BadZipFile, ValueError, EOFError, NotImplementedError, struct.error) as e:
        raise PolicyFormatError(f"cannot read learner file {path}: {e}") from None
    names = [info.filename for info in archive.infolist()]
    for info in archive.infolist():
        problem = None
        if names.count(info.filename) > 1:
            problem = f"the learner file holds {info.filename!r:.60} twice"
        elif info.filename not in MEMBERS:
            problem = f"the learner file holds {info.filename!r:.60}, which is not one of {', '.join(MEMBERS)}"
        elif info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
            problem = f"{info.filename} is compressed with method {info.compress_type}; only stored or deflated"
        if problem is not None:
            archive.close()
            raise PolicyFormatError(problem)
    return archive


@contextlib.contextmanager
def _member(archive: zipfile.ZipFile, member: str) -> Iterator[IO[bytes]]:
    """A member opened as a stream; any damage to the archive is a PolicyFormatError."""
    try:
        info = archive.getinfo(member)
    except KeyError:
        raise PolicyFormatError(f"the learner file has no {member}") from None
    try:
        with archive.open(info) as stream:
            yield stream
    except PolicyFormatError:
        raise
    except (zipfile.BadZipFile, zlib.error, OSError, EOFError, ValueError, NotImplementedError, RuntimeError) as e:
        raise PolicyFormatError(f"{member} is damaged: {str(e)[:100]}") from None


def _read_json(archive: zipfile.ZipFile, member: str, budget: _Budget) -> Any:
    with _member(archive, member) as stream:
        data = _Capped(stream, MAX_JSON_BYTES, f"{member} (at most {MAX_JSON_BYTES} bytes)").read()
    budget.take(len(data), member)
    return parse_json(data, member)


def _npy_header(stream: IO[bytes], member: str) -> tuple[int, np.dtype]:
    """The length and dtype a ``.npy`` stream's header declares, the stream left at the data."""
    capped = _Capped(stream, 12 + NPY_HEADER_TEXT, f"the header of {member}")
    try:
        version = npy.read_magic(capped)
        if version == (1, 0):
            shape, _, dtype = npy.read_array_header_1_0(capped, max_header_size=NPY_HEADER_TEXT)
        elif version == (2, 0):
            shape, _, dtype = npy.read_array_header_2_0(capped, max_header_size=NPY_HEADER_TEXT)
        else:
            raise ValueError(f"unsupported .npy version {version}")
    except PolicyFormatError:
        raise
    except (ValueError, SyntaxError, tokenize.TokenError, RecursionError, TypeError, OverflowError, EOFError) as e:
        first_line = (str(e).splitlines() or [""])[0]
        raise PolicyFormatError(f"{member} is not a numpy array file: {first_line[:100]}") from None
    if len(shape) != 1 or shape[0] < 0:
        raise PolicyFormatError(f"{member} must be one-dimensional, got shape {shape!r:.60}")
    return shape[0], dtype


def _declared(archive: zipfile.ZipFile, name: str) -> tuple[int, np.dtype]:
    """The length and dtype ``name.npy``'s header declares (nothing else is read)."""
    with _member(archive, f"{name}.npy") as stream:
        return _npy_header(stream, f"{name}.npy")


def _array(
    archive: zipfile.ZipFile,
    name: str,
    dtypes: tuple[str, ...],
    budget: _Budget | None,
    *,
    length: int | None = None,
    max_bytes: int | None = None,
) -> np.ndarray:
    """``name.npy`` read as a stream into an array allocated from its header, once the header
    declares one of ``dtypes`` (native byte order) and ``length`` values (if given), at most
    ``max_bytes`` of them (if given), fitting in ``budget`` (if given: None when it was taken
    beforehand)."""
    member = f"{name}.npy"
    with _member(archive, member) as stream:
        n, dtype = _npy_header(stream, member)
        if dtype not in [np.dtype(d) for d in dtypes]:
            expected = " or ".join(dtypes) + ("" if length is None else f" of shape ({length},)")
            raise PolicyFormatError(f"{member} must be {expected}, got {dtype!s:.40} ({n},)")
        if length is not None and n != length:
            raise PolicyFormatError(f"{member} must be {dtypes[0]} of shape ({length},), got {dtype} ({n},)")
        nbytes = n * dtype.itemsize
        if max_bytes is not None and nbytes > max_bytes:
            allowed = max_bytes // dtype.itemsize
            raise PolicyFormatError(f"{member} declares {n} values, more than the {allowed} allowed")
        if budget is not None:
            budget.take(nbytes, member)
        array = np.empty(n, dtype=dtype)
        view = memoryview(array).cast("B")
        done = 0
        while done < nbytes:
            chunk = stream.read(min(CHUNK, nbytes - done))
            if not chunk:
                raise PolicyFormatError(f"{member} ends after {done} of the {nbytes} data bytes its header declares")
            view[done : done + len(chunk)] = chunk
            done += len(chunk)
        if stream.read(1):
            raise PolicyFormatError(f"{member} holds more data than its header declares")
    return array


def _rng(state: Any, what: str) -> np.random.Generator:
    bit_generator = np.random.PCG64()
    try:
        if not isinstance(state, dict) or state.get("bit_generator") != "PCG64":
            raise ValueError("not a PCG64 state")
        bit_generator.state = state
    except (ValueError, TypeError, KeyError, OverflowError) as e:
        raise PolicyFormatError(f"{what} is not a valid PCG64 generator state: {str(e)[:80]}") from None
    return np.random.Generator(bit_generator)


def load_learner(
    path: str | os.PathLike[str],
    classes: dict[str, type[TreeLearner]],
    expected: type | None = None,
    *,
    max_bytes: int | None = None,
) -> TreeLearner:
    """Read and validate a learner file (see the module docstring); ``classes`` maps each
    algorithm name to its learner class; ``max_bytes`` (None: :data:`DEFAULT_MAX_BYTES`) caps
    the bytes the file and its contents may take."""
    max_bytes = DEFAULT_MAX_BYTES if max_bytes is None else check_max_bytes(max_bytes)
    budget = _Budget(max_bytes)
    with open_regular(path, max_bytes) as handle, _open_archive(handle, path) as archive:
        meta = _read_json(archive, "learner.json", budget)
        check_header(meta, FORMAT, VERSION)
        algorithm = meta.get("algorithm")
        if not isinstance(algorithm, str) or algorithm not in classes:
            raise PolicyFormatError(f"unknown algorithm {algorithm!r:.40}; known: {sorted(classes)}")
        cls = classes[algorithm]
        if expected is not None and not issubclass(cls, expected):
            raise PolicyFormatError(f"the file holds a {algorithm} learner, not a {expected.__name__}")
        fresh = _fresh_learner(cls, meta, archive, budget)
        fb = _array(archive, "fb", ("float64",), None, length=fresh._fb.shape[0])
        ib = _array(archive, "ib", ("int64",), None, length=fresh._ib.shape[0])
        uniforms = _array(archive, "uniforms", ("float64",), budget, max_bytes=8 * MAX_UNIFORMS)
    check_state(fresh, fb, ib)
    if not np.all((uniforms >= 0) & (uniforms < 1)):
        raise PolicyFormatError("uniforms.npy must hold float64 draws in [0, 1)")
    k = meta.get("next_uniform")
    if isinstance(k, bool) or not isinstance(k, int) or not 0 <= k <= len(uniforms):
        raise PolicyFormatError(f"next_uniform {k!r:.40} is not an index into the {len(uniforms)} saved draws")
    fresh._fb, fresh._ib = fb, ib  # the arrays just read, rather than a copy of them into the fresh buffers
    fresh._rng = _rng(meta.get("rng"), "rng")
    fresh._env_seeds = _rng(meta.get("env_seed_rng"), "env_seed_rng")
    if "predict_rng" in meta:  # (files written before cqi recorded it draw predictions afresh)
        fresh._predict_rng = _rng(meta["predict_rng"], "predict_rng")
    fresh.env_record = _env_record(meta.get("env"))
    fresh._uniforms = uniforms.tolist()
    fresh._next_uniform = k
    return fresh


def _check_buffers_fit(
    meta: dict[str, Any], archive: zipfile.ZipFile, n_features: int, budget: _Budget
) -> dict[str, int]:
    """Before any learner is built: the buffers' declared dtypes and sizes fit the budget, and
    hold at least the tree sections of ``max_nodes`` nodes (the start of every learner's layout).
    Returns the declared sizes (``{"fb": n, "ib": n}``)."""
    sizes = {}
    for name, dtype in (("fb", "float64"), ("ib", "int64")):
        n, declared = _declared(archive, name)
        if declared != np.dtype(dtype):
            raise PolicyFormatError(f"{name}.npy must be {dtype}, got {declared!s:.40}")
        sizes[name] = n
    budget.take(8 * (sizes["fb"] + sizes["ib"]), "the buffers fb.npy and ib.npy")
    config = meta.get("config")
    max_nodes = config.get("max_nodes") if isinstance(config, dict) else None
    n_actions = meta.get("n_actions")
    counts = (max_nodes, n_actions)
    if all(isinstance(c, int) and not isinstance(c, bool) and c >= 1 for c in counts):
        # Every node takes ints of ib and every action floats of fb; the bounds keep the sums in int64.
        small = max_nodes <= sizes["ib"] and n_actions <= sizes["fb"]
        ints, floats = TREE.size(header(0, max_nodes, n_features, n_actions)[1]) if small else (np.inf, np.inf)
        if ints > sizes["ib"] or floats > sizes["fb"]:
            raise PolicyFormatError(
                f"fb.npy and ib.npy hold {sizes['fb']} and {sizes['ib']} values, too few for the tree alone of "
                f"max_nodes={shown(max_nodes)} with {shown(n_actions)} actions"
            )
    return sizes


def _fresh_learner(cls: type, meta: dict[str, Any], archive: zipfile.ZipFile, budget: _Budget) -> TreeLearner:
    """The learner the saved hyperparameters, spaces and names describe, before any step."""
    dtype = meta.get("observation_dtype")
    if dtype not in ("float32", "float64"):
        raise PolicyFormatError(f"observation_dtype {dtype!r:.20} must be float32 or float64, as low.npy and high.npy")
    low = _array(archive, "low", (dtype,), budget, max_bytes=MAX_BOUNDS_BYTES)
    high = _array(archive, "high", (dtype,), budget, max_bytes=MAX_BOUNDS_BYTES)
    if low.shape != high.shape or len(low) == 0:
        raise PolicyFormatError("low.npy and high.npy must have one, non-zero length")
    n_actions = meta.get("n_actions")
    if isinstance(n_actions, bool) or not isinstance(n_actions, int) or not 1 <= n_actions < 2**20:
        raise PolicyFormatError(f"n_actions {n_actions!r:.40} must be a positive integer")
    names_given = meta.get("names_given")
    if not (isinstance(names_given, list) and len(names_given) == 2 and all(isinstance(x, bool) for x in names_given)):
        raise PolicyFormatError("names_given must be two booleans")
    config = meta.get("config")
    fields = {f.name for f in dataclasses.fields(cls.config_class)}
    later = set(getattr(cls.config_class, "added_later", ()))
    if not isinstance(config, dict) or not fields - later <= set(config) <= fields:
        raise PolicyFormatError(f"config must have the keys {sorted(fields - later)} (and may have {sorted(later)})")
    sizes = _check_buffers_fit(meta, archive, len(low), budget)
    try:
        settings = cls.config_class(**config)
        expected = cls.buffer_sizes(settings, len(low), n_actions)
    except (ValueError, TypeError, ArithmeticError) as e:
        raise PolicyFormatError(f"the saved learner's settings are invalid: {str(e)[:200]}") from None
    declared = (sizes["ib"], sizes["fb"])
    if declared != expected:  # checked before the learner (and its buffers) is built
        raise PolicyFormatError(
            f"ib.npy and fb.npy hold {declared[0]} and {declared[1]} values; the saved settings give {expected}"
        )
    try:
        # An integer overflow in the buffer sizes the settings give is an error, not a wrap-around
        # (a wrapped size would give buffers smaller than the kernels index).
        with np.errstate(over="raise"):
            space = gym.spaces.Box(low, high, dtype=low.dtype)
            agent = cls(
                space,
                action_space_of(meta, n_actions),
                **config,
                seed=meta.get("seed"),
                feature_names=meta.get("feature_names"),
                action_names=meta.get("action_names"),
            )
    except (ValueError, TypeError, ArithmeticError) as e:
        raise PolicyFormatError(f"the saved learner's settings are invalid: {str(e)[:200]}") from None
    if "action_set" in meta and agent.action_set != action_set_of(meta["action_set"]):
        raise PolicyFormatError("the saved action set is not the one the saved settings make")
    agent._named = tuple(names_given)
    return agent


def action_space_of(meta: dict[str, Any], n_actions: int) -> gym.spaces.Space:
    """The learner's action space: Discrete, or the Box its saved action set acts in."""
    if "action_set" not in meta:
        return gym.spaces.Discrete(n_actions)
    actions = action_set_of(meta["action_set"])
    if actions.n != n_actions:
        raise PolicyFormatError(f"the saved action set has {actions.n} actions, n_actions says {n_actions}")
    low, high = actions.low.reshape(actions.shape), actions.high.reshape(actions.shape)
    return gym.spaces.Box(low.astype(actions.dtype), high.astype(actions.dtype), dtype=actions.dtype)


def _env_record(record: Any) -> dict[str, Any] | None:
    """The saved ``env_record`` (see ``cqi.training.loop.env_record``), checked for its shape."""
    if record is None:
        return None
    ok = (
        isinstance(record, dict)
        and isinstance(record.get("id"), str)
        and isinstance(record.get("kwargs"), dict)
        and (record.get("max_episode_steps") is None or isinstance(record.get("max_episode_steps"), int))
    )
    if not ok:
        raise PolicyFormatError("env must be null or an object with id, kwargs and max_episode_steps")
    return record


def _fail(what: str) -> PolicyFormatError:
    return PolicyFormatError(f"learner state: {what}")


def check_state(fresh: TreeLearner, fb: np.ndarray, ib: np.ndarray) -> None:
    """Raise unless ``(fb, ib)`` is a state the learner could have reached (see module docs)."""
    header = [i for i in range(INT_HEADER) if i not in {*DYNAMIC_INTS, *fresh.dynamic_int_header}]
    bad = [i for i in header if ib[i] != fresh._ib[i]]
    if bad:
        raise _fail(f"int header entry {bad[0]} is {ib[bad[0]]}, but the saved settings give {fresh._ib[bad[0]]}")
    floats = [i for i in range(FLOAT_HEADER) if i not in set(fresh.dynamic_float_header)]
    bad = [i for i in floats if not (fb[i] == fresh._fb[i] or (np.isnan(fb[i]) and np.isnan(fresh._fb[i])))]
    if bad:
        raise _fail(f"float header entry {bad[0]} is {fb[bad[0]]}, but the saved settings give {fresh._fb[bad[0]]}")
    max_nodes = int(ib[I_MAX_NODES])
    n = int(ib[I_N_NODES])
    if not (1 <= n <= max_nodes and n % 2 == 1):
        raise _fail(f"n_nodes {n} must be odd and in [1, {max_nodes}]")
    if ib[I_N_SLOTS] != leaves_in(n):
        raise _fail(f"{ib[I_N_SLOTS]} leaf slots in use for {leaves_in(n)} leaves")
    if ib[I_STEPS] < 0:
        raise _fail(f"step count {ib[I_STEPS]} is negative")
    if not -1 <= ib[I_LAST_ACTION] < fresh.n_actions:
        raise _fail(f"last action {ib[I_LAST_ACTION]} is not an action")
    t = tree_views(fb, ib)
    try:
        TreePolicy(
            t.feature[:n], t.threshold[:n], t.children_left[:n], t.children_right[:n], t.q[:n],
            feature_names=fresh.feature_names, action_names=fresh.action_names,
        )  # fmt: skip
    except PolicyFormatError as e:
        raise _fail(str(e)) from None
    leaves = np.flatnonzero(t.feature[:n] < 0)
    branches = np.flatnonzero(t.feature[:n] >= 0)
    if t.parent[0] != -1 or any(
        t.parent[t.children_left[b]] != b or t.parent[t.children_right[b]] != b for b in branches
    ):
        raise _fail("parent links disagree with the children")
    slots = t.slot[leaves]
    if np.any(t.slot[branches] != -1) or sorted(slots.tolist()) != list(range(len(leaves))):
        raise _fail("every leaf needs its own slot in [0, leaves) and branches none")
    for which in (I_LAST_LEAF, I_NEXT_LEAF):
        k = int(ib[which])
        if k != -1 and not (0 <= k < n and t.feature[k] < 0):
            raise _fail(f"remembered leaf {k} is not a leaf of the tree")
    if not np.isfinite(t.visits[:n]).all() or np.any((t.visits[:n] < 0) | (t.visits[:n] > 1)):
        raise _fail("visit frequencies must lie in [0, 1]")
    if not (np.isfinite(t.threshold[:n]).all() and np.isfinite(t.q[:n]).all()):
        raise _fail("thresholds and Q values must be finite")
    if np.abs(t.q[:n]).max(initial=0.0) > MAX_VALUE:
        raise _fail(f"Q values must lie within +-{MAX_VALUE:g}, the range a learner keeps them in")
    if np.isnan(t.box_low[:n]).any() or np.isnan(t.box_high[:n]).any():
        raise _fail("node boxes must not hold NaN")
    fresh.check_learner_state(fb, ib, n)
