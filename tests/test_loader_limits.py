"""Loaders under hostile files: what is not a regular file, files and zip members larger than
their caps, zip bombs, ``.npy`` headers that lie, repeated JSON keys, settings that overflow; and
writers that are interrupted half-way. Every malformed input must raise PolicyFormatError,
quickly and in little memory; the worst cases run in a subprocess that reports its peak memory."""

from __future__ import annotations

import io
import json
import os
import re
import socket
import struct
import subprocess
import sys
import threading
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest

import cqi
from cqi import PolicyFormatError, TreePolicy, load_policy, save_policy
from cqi.policy.io import read_capped, read_json
from cqi.training.checkpoints import DEFAULT_MAX_BYTES, MAX_JSON_BYTES
from mdps import ThresholdMDP

MIB = 2**20
POSIX = os.name == "posix"


def small_policy(**kw) -> TreePolicy:
    return TreePolicy([0, -1, -1], [0.5, 0, 0], [1, -1, -1], [2, -1, -1], [[0, 0], [1, 0], [0, 1]], **kw)


def policy_text(**changes) -> dict:
    return {**small_policy().to_dict(), **changes}


# -- zips and .npy files written by hand ---------------------------------------------------------
def npy(header: str | bytes, data: bytes = b"", version: tuple[int, int] = (1, 0)) -> bytes:
    text = header.encode("latin1") if isinstance(header, str) else header
    size = struct.pack("<H" if version[0] == 1 else "<I", len(text))
    return b"\x93NUMPY" + bytes(version) + size + text + data


def npy_header(descr: str, shape: tuple, fortran: bool = False) -> str:
    text = f"{{'descr': {descr!r}, 'fortran_order': {fortran!r}, 'shape': {shape!r}, }}"
    return text + " " * (-(len(text) + 11) % 64) + "\n"


def deflated(prefix: bytes, zero_mib: int) -> tuple[bytes, int, int]:
    """A raw deflate stream of ``prefix`` then ``zero_mib`` MiB of zeros (made in well under a
    second: after a full flush, every MiB of zeros compresses to the same bytes), with its CRC
    and inflated size."""
    block = bytes(MIB)
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    head = c.compress(prefix) + c.flush(zlib.Z_FULL_FLUSH)
    crc = zlib.crc32(prefix)
    parts = [head]
    if zero_mib:
        first = c.compress(block) + c.flush(zlib.Z_FULL_FLUSH)
        again = c.compress(block) + c.flush(zlib.Z_FULL_FLUSH) if zero_mib > 1 else b""
        parts += [first] + [again] * (zero_mib - 1)
        for _ in range(zero_mib):
            crc = zlib.crc32(block, crc)
    parts.append(c.flush())
    return b"".join(parts), crc, len(prefix) + zero_mib * MIB


def raw_zip(entries: list[tuple[str, bytes, int, int, int]], flags: int = 0) -> bytes:
    """A zip of ``(name, payload, crc, size, method)`` entries, sizes written as given."""
    out, central = bytearray(), bytearray()
    for name, payload, crc, size, method in entries:
        n = name.encode()
        offset = len(out)
        out += struct.pack("<4s5H3L2H", b"PK\x03\x04", 20, flags, method, 0, 0, crc, len(payload), size, len(n), 0)
        out += n + payload
        central += struct.pack(
            "<4s6H3L5H2L", b"PK\x01\x02", 20, 20, flags, method, 0, 0, crc, len(payload), size, len(n), 0, 0, 0, 0, 0,
            offset,
        )  # fmt: skip
        central += n
    end = struct.pack("<4s4H2LH", b"PK\x05\x06", 0, 0, len(entries), len(entries), len(central), len(out), 0)
    return bytes(out + central + end)


def stored(name: str, data: bytes) -> tuple[str, bytes, int, int, int]:
    return name, data, zlib.crc32(data), len(data), zipfile.ZIP_STORED


def members(path: Path) -> dict[str, bytes]:
    with zipfile.ZipFile(path) as archive:
        return {name: archive.read(name) for name in archive.namelist()}


def with_members(saved: Path, out: Path, **replace: bytes | tuple) -> Path:
    """``saved`` rewritten with some members replaced: bytes are stored, a tuple is a ready entry."""
    entries = []
    for name, data in members(saved).items():
        new = replace.get(name.replace(".", "_"), data)
        entries.append(new if isinstance(new, tuple) else stored(name, new))
    out.write_bytes(raw_zip(entries))
    return out


@pytest.fixture(scope="module")
def saved(tmp_path_factory) -> Path:
    env = ThresholdMDP(0.6, 1)
    agent = cqi.CQI(env.observation_space, env.action_space, alpha=0.1, split_threshold_max=0.05, max_nodes=31, seed=1)
    agent.learn(env, 3_000)
    agent.act(np.array([0.2, 0.3]), 0.5)
    assert agent.n_nodes > 1 and agent._uniforms
    return agent.save(tmp_path_factory.mktemp("learner") / "agent.zip")


# -- things that are not regular files -----------------------------------------------------------
def load_in_thread(load, path) -> BaseException | object:
    """``load(path)`` in a daemon thread; what it raised or returned, or ``TimeoutError`` if it
    was still blocked after 10 s (it is then unblocked by opening the FIFO's other end)."""
    result: list = []

    def run() -> None:
        try:
            result.append(load(path))
        except BaseException as e:
            result.append(e)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(10)
    if thread.is_alive():
        with open(path, "wb"):  # lets a blocked open of the FIFO return
            pass
        thread.join(10)
        return TimeoutError("the loader blocked on the FIFO")
    return result[0]


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs named pipes")
@pytest.mark.parametrize("load", [load_policy, cqi.load_learner], ids=["policy", "learner"])
def test_a_fifo_is_refused_without_blocking(tmp_path, load):
    fifo = tmp_path / "pipe.json"
    os.mkfifo(fifo)
    outcome = load_in_thread(load, fifo)
    assert isinstance(outcome, PolicyFormatError), outcome
    assert "named pipe (FIFO), not a regular file" in str(outcome)


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs named pipes")
def test_a_fifo_put_in_place_after_the_check_cannot_block_the_open(tmp_path, monkeypatch):
    """The race: the path is a regular file when checked, a FIFO when opened (simulated by a
    check that sees a regular file). The open itself must not block, and the descriptor's own
    type is checked."""
    fifo = tmp_path / "pipe.json"
    os.mkfifo(fifo)
    regular = os.stat(__file__)
    real_stat = os.stat
    monkeypatch.setattr(os, "stat", lambda path, *a, **k: regular if Path(path) == fifo else real_stat(path, *a, **k))
    outcome = load_in_thread(load_policy, fifo)
    assert isinstance(outcome, PolicyFormatError) and "named pipe (FIFO), not a regular file" in str(outcome), outcome


@pytest.mark.parametrize("load", [load_policy, cqi.load_learner], ids=["policy", "learner"])
def test_folders_sockets_and_missing_files_are_refused(tmp_path, load):
    with pytest.raises(PolicyFormatError, match="is a folder, not a regular file"):
        load(tmp_path)
    with pytest.raises(PolicyFormatError, match=r"cannot read .*missing"):
        load(tmp_path / "missing.json")
    with pytest.raises(PolicyFormatError, match="cannot read"):
        load("bad\0path")
    if POSIX and hasattr(socket, "AF_UNIX") and len(str(tmp_path)) < 90:
        with socket.socket(socket.AF_UNIX) as s:
            s.bind(str(tmp_path / "s"))
            with pytest.raises(PolicyFormatError, match="is a socket, not a regular file"):
                load(tmp_path / "s")


# -- caps on bytes read --------------------------------------------------------------------------
def test_policy_files_over_max_bytes_are_refused(tmp_path):
    path = save_policy(small_policy(), tmp_path / "p.json")
    size = path.stat().st_size
    assert load_policy(path, max_bytes=size) == small_policy()  # the cap is inclusive
    with pytest.raises(PolicyFormatError, match=f"holds {size} bytes, more than max_bytes={size - 1}"):
        load_policy(path, max_bytes=size - 1)
    with pytest.raises(PolicyFormatError, match="max_bytes"):
        read_json(path, max_bytes=10)
    for bad in (0, -1, True, 1.5, "64"):
        with pytest.raises(ValueError, match="max_bytes must be a positive integer"):
            load_policy(path, max_bytes=bad)


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="needs Linux /proc")
def test_the_cap_holds_while_reading_a_file_whose_size_says_zero():
    """/proc files are regular files whose stat size is 0 whatever they hold."""
    assert os.stat("/proc/self/status").st_size == 0
    with pytest.raises(PolicyFormatError, match="holds more than max_bytes=100 bytes"):
        load_policy("/proc/self/status", max_bytes=100)


class Endless(io.RawIOBase):
    """A stream of 64 MiB of zeros (endless, as far as a reader capped at 1000 bytes can tell)
    that counts what is read from it."""

    def __init__(self) -> None:
        self.given = 0

    def readable(self) -> bool:
        return True

    def readinto(self, buffer) -> int:
        n = min(len(buffer), 1 << 16, 64 * MIB - self.given)
        buffer[:n] = bytes(n)
        self.given += n
        return n


def test_read_capped_stops_after_one_byte_more_than_the_cap():
    stream = Endless()
    with pytest.raises(PolicyFormatError, match="more than max_bytes=1000"):
        read_capped(io.BufferedReader(stream, buffer_size=1), 1000, "an endless stream")
    assert stream.given <= 1001 + (1 << 16)


# -- repeated keys ---------------------------------------------------------------------------------
def test_repeated_keys_are_refused_and_named(tmp_path):
    good = json.dumps(small_policy().to_dict())
    cases = {
        "format": good.replace('"format": "cqi.tree"', '"format": "cqi.tree", "format": "cqi.tree"'),
        "left": good.replace('"left": 1', '"left": 1, "left": 1'),
        "q": good.replace('"q": [1.0, 0.0]', '"q": [9.0, 9.0], "q": [1.0, 0.0]'),
        "": good[:-1] + ', "metadata": {"": 1, "": 2}}',
    }
    for key, text in cases.items():
        path = tmp_path / "dup.json"
        path.write_text(text, encoding="utf-8")
        with pytest.raises(PolicyFormatError, match=f"has the key '{key}' twice"):
            load_policy(path)
    (tmp_path / "ok.json").write_text(good, encoding="utf-8")
    assert load_policy(tmp_path / "ok.json") == small_policy()


def test_repeated_keys_in_learner_json_are_refused(saved, tmp_path):
    meta = members(saved)["learner.json"].decode()
    dup = meta.replace('"version": 1', '"version": 1, "version": 1', 1)
    assert dup != meta
    bad = with_members(saved, tmp_path / "dup.zip", learner_json=dup.encode())
    with pytest.raises(PolicyFormatError, match=r"learner.json: a JSON object has the key 'version' twice"):
        cqi.load_learner(bad)


# -- interrupted writes ----------------------------------------------------------------------------
class HalfWriter:
    """A file object that writes half of the first thing it is given, then is interrupted."""

    def __init__(self, handle) -> None:
        self._handle = handle

    def write(self, data):
        self._handle.write(data[: len(data) // 2])
        self._handle.flush()
        raise KeyboardInterrupt

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return self._handle.__exit__(*exc)

    def __getattr__(self, name):
        return getattr(self._handle, name)


def interrupted_writes(monkeypatch) -> None:
    real_open = io.open

    def open_(file, mode="r", *args, **kwargs):
        handle = real_open(file, mode, *args, **kwargs)
        return HalfWriter(handle) if any(c in mode for c in "wax+") else handle

    monkeypatch.setattr(io, "open", open_)


def interrupted_arrays(monkeypatch, at_call: int) -> None:
    real_save = np.save
    calls = []

    def save(*args, **kwargs):
        calls.append(1)
        if len(calls) == at_call:
            raise KeyboardInterrupt
        return real_save(*args, **kwargs)

    monkeypatch.setattr(np, "save", save)


def test_an_interrupted_save_policy_leaves_the_earlier_file(tmp_path, monkeypatch):
    path = save_policy(small_policy(), tmp_path / "policy.json")
    before = path.read_bytes()
    with monkeypatch.context() as m:
        interrupted_writes(m)
        with pytest.raises(KeyboardInterrupt):
            save_policy(small_policy(action_names=["other", "names"]), path)
    assert path.read_bytes() == before and load_policy(path) == small_policy()
    assert [p.name for p in tmp_path.iterdir()] == ["policy.json"]  # no temporary file left


def test_an_interrupted_save_learner_leaves_the_earlier_file(saved, tmp_path, monkeypatch):
    agent = cqi.load_learner(saved)
    path = agent.save(tmp_path / "agent.zip")
    before = path.read_bytes()
    for interrupt in ("file", "array"):
        with monkeypatch.context() as m:
            if interrupt == "file":
                interrupted_writes(m)
            else:  # the third array fails to serialise, after two members are written
                interrupted_arrays(m, at_call=3)
            with pytest.raises(KeyboardInterrupt):
                agent.save(path)
        assert path.read_bytes() == before, interrupt
        assert [p.name for p in tmp_path.iterdir()] == ["agent.zip"]
    assert cqi.load_learner(path).n_nodes == agent.n_nodes


# -- learner files: the cap on what a load may allocate --------------------------------------------
def test_max_bytes_caps_learner_loads_and_reaches_every_entry_point(saved):
    contents = sum(len(data) for data in members(saved).values())
    cap = max(saved.stat().st_size, contents // 2)  # room for the file, not for what it holds
    assert DEFAULT_MAX_BYTES == 2**30 and cap < contents < 10 * MIB
    agent = cqi.load_learner(saved)
    for load in (cqi.load_learner, cqi.CQI.load, cqi.learners.base.TreeLearner.load):
        assert load(saved, max_bytes=contents).n_nodes == agent.n_nodes
        with pytest.raises(PolicyFormatError, match=f"more than the .* left of max_bytes={cap}; .*larger max_bytes"):
            load(saved, max_bytes=cap)
    with pytest.raises(PolicyFormatError, match="more than max_bytes=100"):  # the file itself, by its size
        cqi.load_learner(saved, max_bytes=100)
    with pytest.raises(ValueError, match="max_bytes must be a positive integer"):
        cqi.CQI.load(saved, max_bytes=0)


def test_a_learner_of_two_million_nodes_is_refused_before_anything_is_allocated(saved, tmp_path):
    """learner.json of a max_nodes=2,000,000 learner, its buffers' headers declaring 1.6 GB
    (no data needs to follow them: the load stops at the headers)."""
    meta = json.loads(members(saved)["learner.json"])
    meta["config"]["max_nodes"] = 2_000_000
    fb = npy(npy_header("<f8", (193_500_080,)))
    ib = npy(npy_header("<i8", (10_000_036,)))
    bad = with_members(saved, tmp_path / "big.zip", learner_json=json.dumps(meta).encode(), fb_npy=fb, ib_npy=ib)
    with pytest.raises(PolicyFormatError, match=r"fb.npy and ib.npy would take 1628000928 bytes, more than the"):
        cqi.load_learner(bad)


def test_settings_that_disagree_with_the_arrays_are_refused_before_building_the_learner(saved, tmp_path):
    meta = json.loads(members(saved)["learner.json"])
    meta["config"]["max_nodes"] = 5_000_001
    bad = with_members(saved, tmp_path / "liar.zip", learner_json=json.dumps(meta).encode())
    with pytest.raises(PolicyFormatError, match="too few for the tree alone of max_nodes=5000001"):
        cqi.load_learner(bad)


OVERFLOWS = [
    (dict(max_nodes=10**30), "too few for the tree alone of max_nodes=an integer of 100 bits"),
    (dict(num_splits=10**30), r"settings are invalid: num_splits must be an integer in \[1, 1048576\]"),
    (
        dict(num_splits=2**62),
        r"settings are invalid: num_splits must be an integer in \[1, 1048576\]",
    ),  # once a crash
    (
        dict(num_splits=2**20),
        r"ib.npy and fb.npy hold 189 and 1150 values; the saved settings give \(189, 301990174\)",
    ),
    (dict(max_nodes=True), "settings are invalid"),
]


@pytest.fixture(scope="module")
def overflowed(saved, tmp_path_factory) -> dict[str, dict]:
    """Each of OVERFLOWS' learners loaded in one subprocess, by ``repr(change)``."""
    folder = tmp_path_factory.mktemp("overflow")
    cases = {}
    for i, (change, _) in enumerate(OVERFLOWS):
        meta = json.loads(members(saved)["learner.json"])
        meta["config"].update(change)
        bad = with_members(saved, folder / f"overflow{i}.zip", learner_json=json.dumps(meta).encode())
        cases[repr(change)] = f"cqi.load_learner({str(bad)!r})"
    return isolated(cases)


@pytest.mark.parametrize(("change", "message"), OVERFLOWS)
def test_settings_that_overflow_are_refused(overflowed, change, message):
    """Run in a subprocess: a size that wraps around in int64 once made the learner write past
    its buffers (a segmentation fault)."""
    outcome = overflowed[repr(change)]
    assert outcome["error"] == "PolicyFormatError" and re.search(message, outcome["message"]), outcome


# -- .npy headers that lie -------------------------------------------------------------------------
V2_ENDLESS = b"\x93NUMPY\x02\x00" + struct.pack("<I", 2**32 - 1) + b" " * MIB
HUGE_SHAPE = "{'descr': '<f8', 'fortran_order': False, 'shape': (1" + "0" * 5000 + ",), }"
NESTED = "{'descr': '<f8', 'fortran_order': False, 'shape': " + "(" * 3000 + ")" * 3000 + "}"


@pytest.mark.parametrize(
    ("member", "data", "message"),
    [
        ("fb", npy(npy_header("<f8", (10**12,))), "fb.npy and ib.npy would take 8000000.* max_bytes"),
        ("ib", npy(npy_header("<i8", (2**62,))), "would take .* max_bytes"),
        ("uniforms", npy(npy_header("<f8", (10**12,))), "uniforms.npy declares 1000000000000 values, more than"),
        ("low", npy(npy_header("<f8", (10**12,))), "low.npy declares 1000000000000 values, more than the 100000"),
        ("high", npy(npy_header("<f8", (10**12,))), "high.npy declares .* more than"),
        ("fb", npy(npy_header("<V1000000000", (3,))), "fb.npy must be float64, got"),
        ("fb", npy(npy_header("|O", (3,))), "fb.npy must be float64, got object"),
        ("ib", npy(npy_header(">i8", (3,))), "ib.npy must be int64, got >i8"),
        ("uniforms", npy(npy_header("<f4", (3,))), "uniforms.npy must be float64"),
        ("fb", npy(npy_header("<f8", (3, 4))), "fb.npy must be one-dimensional, got shape \\(3, 4\\)"),
        ("fb", npy(npy_header("<f8", ())), "one-dimensional"),
        ("fb", npy(npy_header("<f8", (-5,))), "one-dimensional"),
        ("fb", npy(HUGE_SHAPE), "fb.npy is not a numpy array file"),
        ("fb", npy(NESTED), "fb.npy is not a numpy array file"),
        ("fb", npy("x" * 20_000), "the header of fb.npy is too long"),
        ("fb", V2_ENDLESS, "the header of fb.npy is too long"),
        ("fb", npy(npy_header("<f8", (3,)), version=(3, 0)), "unsupported .npy version \\(3, 0\\)"),
        ("fb", npy(npy_header("<f8", (3,)), version=(9, 9)), "fb.npy is not a numpy array file"),
        ("fb", npy("[1, 2]"), "fb.npy is not a numpy array file: Header is not a dictionary"),
        ("fb", b"\x93NUMPY", "fb.npy is not a numpy array file"),
        ("fb", b"", "fb.npy is not a numpy array file"),
    ],
)
def test_lying_npy_headers_are_refused_before_allocating(saved, tmp_path, member, data, message):
    bad = with_members(saved, tmp_path / "lies.zip", **{f"{member}_npy": data})
    with pytest.raises(PolicyFormatError, match=message):
        cqi.load_learner(bad)


def test_arrays_must_end_where_their_header_says(saved, tmp_path):
    real = members(saved)["uniforms.npy"]
    for data, message in (
        (real[:-3], "uniforms.npy ends after .* of the .* data bytes its header declares"),
        (real + b"\0", "uniforms.npy holds more data than its header declares"),
    ):
        with pytest.raises(PolicyFormatError, match=message):
            cqi.load_learner(with_members(saved, tmp_path / "ends.zip", uniforms_npy=data))


# -- zip bombs and damaged archives ----------------------------------------------------------------
def test_members_that_inflate_past_their_cap_are_refused(saved, tmp_path):
    real = members(saved)
    bomb = deflated(b"", 64)  # 64 MiB of zeros
    cases = {
        "learner.json (at most 1048576 bytes) is too long": dict(
            learner_json=("learner.json", *bomb, zipfile.ZIP_DEFLATED)
        ),
        "learner.json is damaged: Bad CRC-32": dict(  # the zip says 1000 bytes: zipfile stops there
            learner_json=("learner.json", *bomb[:2], 1000, zipfile.ZIP_DEFLATED)
        ),
        "fb.npy holds more data than its header declares": dict(
            fb_npy=("fb.npy", *deflated(real["fb.npy"], 64), zipfile.ZIP_DEFLATED)
        ),
        "uniforms.npy holds more data": dict(
            uniforms_npy=("uniforms.npy", *deflated(real["uniforms.npy"], 64), zipfile.ZIP_DEFLATED)
        ),
    }
    for message, change in cases.items():
        with pytest.raises(PolicyFormatError, match=re.escape(message)):
            cqi.load_learner(with_members(saved, tmp_path / "bomb.zip", **change))
    assert MAX_JSON_BYTES == MIB


def test_truncated_and_damaged_archives_are_refused(saved, tmp_path):
    raw = saved.read_bytes()
    path = tmp_path / "cut.zip"
    for cut in [*range(0, len(raw), max(1, len(raw) // 40)), len(raw) - 1]:
        path.write_bytes(raw[:cut])
        with pytest.raises(PolicyFormatError):
            cqi.load_learner(path)
    entries = [stored(name, data) for name, data in members(saved).items()]
    bz2 = [(*e[:4], zipfile.ZIP_BZIP2) if e[0] == "fb.npy" else e for e in entries]
    cases = {
        "lists 106 entries": entries + [stored(f"junk{i}", b"") for i in range(100)],
        "holds 'extra.txt', which is not one of": [*entries, stored("extra.txt", b"hi")],
        "holds 'fb.npy' twice": [*entries, stored("fb.npy", b"")],
        "fb.npy is compressed with method 12; only stored or deflated": bz2,
        "has no ib.npy": [e for e in entries if e[0] != "ib.npy"],
    }
    for message, zip_entries in cases.items():
        path.write_bytes(raw_zip(zip_entries))
        with pytest.raises(PolicyFormatError, match=message):
            cqi.load_learner(path)
    path.write_bytes(raw_zip(entries, flags=0x1))  # every member "encrypted"
    with pytest.raises(PolicyFormatError, match=r"learner.json is damaged: .*encrypted"):
        cqi.load_learner(path)
    path.write_bytes(raw_zip([(*e[:2], e[2] ^ 1, *e[3:]) for e in entries]))  # wrong CRCs
    with pytest.raises(PolicyFormatError, match=r"learner.json is damaged: Bad CRC-32"):
        cqi.load_learner(path)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (b"[" * (MAX_JSON_BYTES - 1), "learner.json is not valid JSON"),
        (b'{"a": ' * 100_000, "learner.json is not valid JSON"),
        (b'{"format": "cqi.learner", "version": 1' + b"0" * 6000 + b"}", "learner.json is not valid JSON"),
        (b'{"format": "cqi.learner", "version": 1e999999}', 'unsupported "version" inf'),
        (b"\xff\xfe{}", "learner.json is not UTF-8"),
        (b"NaN", "expected a JSON object"),
    ],
)
def test_hostile_learner_json_is_refused(saved, tmp_path, text, message):
    with pytest.raises(PolicyFormatError, match=message):
        cqi.load_learner(with_members(saved, tmp_path / "json.zip", learner_json=text))


def test_a_well_formed_archive_written_by_hand_still_loads(saved, tmp_path):
    """The hand-written zips above differ from saved files only where a test says."""
    again = with_members(saved, tmp_path / "same.zip")
    assert cqi.load_learner(again).policy == cqi.load_learner(saved).policy


# -- the worst cases, in a subprocess that reports its peak memory after each ---------------------------
ISOLATED = """
import json, resource, sys, time
def peak_mb():  # VmHWM: the peak of this program alone (ru_maxrss may count the parent's, from before exec)
    try:
        with open("/proc/self/status") as status:
            return next(int(line.split()[1]) / 1024 for line in status if line.startswith("VmHWM:"))
    except (OSError, StopIteration):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
sys.path.insert(0, {tests!r})
import gymnasium as gym
import cqi
cqi.CQI(gym.spaces.Box(0.0, 1.0, (1,)), gym.spaces.Discrete(2))  # compiles what building a learner runs
for name, code in json.loads(sys.argv[1]).items():
    print(json.dumps({{"starting": name}}), flush=True)
    baseline = peak_mb()
    start = time.perf_counter()
    out = {{"error": None, "message": ""}}
    try:
        exec(code, {{"cqi": cqi}})
    except BaseException as e:
        out = {{"error": type(e).__name__, "message": str(e)}}
    out["seconds"] = time.perf_counter() - start
    out["maxrss_mb"], out["baseline_mb"] = peak_mb(), baseline
    print(json.dumps({{name: out}}), flush=True)
"""


def isolated(cases: dict[str, str], timeout: float = 600) -> dict[str, dict]:
    """Run each of ``cases`` (name: code), one after the other, in one fresh interpreter (``cqi``
    imported, its learner-building kernels compiled); by name, what it raised, its time and the
    process's peak memory once it was done (VmHWM, MB: the peak of that case or of one before it,
    so at least that case's own). A subprocess killed or timed out fails every test of it, and
    names the case it was running."""
    script = ISOLATED.format(tests=str(Path(__file__).parent))
    command = [sys.executable, "-c", script, json.dumps(cases)]
    done = subprocess.run(command, capture_output=True, text=True, timeout=timeout)
    lines = [json.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]
    assert done.returncode == 0, (done.returncode, lines[-1:], done.stderr[-2000:])
    outcomes = {name: out for line in lines for name, out in line.items() if name != "starting"}
    assert outcomes.keys() == cases.keys(), (lines, done.stderr[-2000:])
    return outcomes


@pytest.fixture(scope="module")
def worst(saved, tmp_path_factory) -> dict[str, dict]:
    """The worst cases, by name: what loading each one's file did, all in one subprocess."""
    folder = tmp_path_factory.mktemp("worst")
    real = members(saved)
    gib_bomb = deflated(b"", 1024)
    files = {
        "learner.json inflating to 1 GiB": with_members(
            saved, folder / "json_bomb.zip", learner_json=("learner.json", *gib_bomb, zipfile.ZIP_DEFLATED)
        ),
        "fb.npy inflating to 1 GiB": with_members(
            saved, folder / "fb_bomb.zip", fb_npy=("fb.npy", *deflated(real["fb.npy"], 1024), zipfile.ZIP_DEFLATED)
        ),
        "fb.npy declaring shape (1e12,)": with_members(
            saved, folder / "fb_lies.zip", fb_npy=npy(npy_header("<f8", (10**12,)))
        ),
        "uniforms.npy declaring shape (1e12,)": with_members(
            saved, folder / "u_lies.zip", uniforms_npy=npy(npy_header("<f8", (10**12,)))
        ),
    }
    cases = {name: f"cqi.load_learner({str(path)!r})" for name, path in files.items()}
    if os.path.exists("/dev/zero"):
        link = folder / "zero.json"
        link.symlink_to("/dev/zero")
        cases["load_policy of a symlink to /dev/zero"] = f"cqi.load_policy({str(link)!r})"
        cases["load_learner of /dev/zero"] = "cqi.load_learner('/dev/zero')"
    big = folder / "big.json"
    big.write_bytes(b"[" + b"0," * (40 * MIB) + b"0]")  # 80 MiB, over the 64 MiB default
    cases["an 80 MiB policy file"] = f"cqi.load_policy({str(big)!r})"
    # Last, as it may take more memory than the worst cases may: a valid 100,000-deep chain.
    n = 100_000
    feature = np.r_[np.zeros(n, dtype=np.int64), -np.ones(n + 1, dtype=np.int64)]
    left = np.r_[n + np.arange(n), -np.ones(n + 1, dtype=np.int64)]
    right = np.r_[np.arange(1, n), [2 * n], -np.ones(n + 1, dtype=np.int64)]
    chain = TreePolicy(feature, np.arange(2 * n + 1, dtype=float), left, right, np.zeros((2 * n + 1, 2)))
    path = save_policy(chain, folder / "chain.json")
    assert path.stat().st_size < DEFAULT_MAX_BYTES
    cases[CHAIN] = (
        f"p = cqi.load_policy({str(path)!r}); t = p.to_text(); d = p.to_dot()\n"
        "assert p.depth == 100_000 and len(t) < 400 * p.n_nodes and len(d) < 200 * p.n_nodes"
    )
    return isolated(cases)


CHAIN = "a valid 100,000-deep chain"


WORST = {
    "learner.json inflating to 1 GiB": "learner.json \\(at most 1048576 bytes\\) is too long",
    "fb.npy inflating to 1 GiB": "fb.npy holds more data than its header declares",
    "fb.npy declaring shape (1e12,)": "would take 8000000.* bytes, more than",
    "uniforms.npy declaring shape (1e12,)": "uniforms.npy declares 1000000000000 values",
    "load_policy of a symlink to /dev/zero": "is a character device, not a regular file",
    "load_learner of /dev/zero": "is a character device, not a regular file",
    "an 80 MiB policy file": "holds 83886083 bytes, more than max_bytes=67108864",
}


@pytest.mark.parametrize("case", WORST)
def test_worst_cases_fail_fast_in_little_memory(worst, case):
    if case not in worst:
        pytest.skip("needs /dev/zero")
    outcome = worst[case]
    assert outcome["error"] == "PolicyFormatError" and re.search(WORST[case], outcome["message"]), outcome
    assert outcome["maxrss_mb"] < 500, outcome  # and fast: the subprocess's timeout fails them all if one hangs


def test_a_valid_100000_deep_chain_loads_within_the_default_cap(worst):
    outcome = worst[CHAIN]  # (its file is checked to be under the default cap where it is made)
    assert outcome["error"] is None and outcome["maxrss_mb"] < 1000, outcome
