"""Reading and writing policy files: the JSON of ``TreePolicy.to_dict()``, validated on load
(see :mod:`cqi.policy.format`); nothing in a file is ever executed or unpickled.

Reading trusts nothing about the file either:

* only a regular file is read: a named pipe, a device (``/dev/zero``), a folder or a socket is
  refused before it is opened for reading (and the check is repeated on the open descriptor,
  which is opened non-blocking, so a FIFO can never block the reader);
* at most ``max_bytes`` bytes are read (default :data:`DEFAULT_MAX_BYTES`, 64 MiB, which holds a
  policy of several hundred thousand nodes); a larger file is refused before or while reading,
  never read whole. Parsing takes more memory than the text: up to about 27 times its size for
  text made of tiny JSON objects (63 MiB of ``[{}, {}, ...]`` parse to about 1.8 GB), so pass a
  smaller ``max_bytes`` when reading files from strangers on a small machine;
* a JSON object with the same key twice is refused (JSON itself would keep the last one);
* every failure is a :class:`cqi.PolicyFormatError` naming the file and the problem.

Writing is atomic (:func:`cqi.files.write_text`): an interrupted save leaves the earlier file as
it was.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import IO, Any

from cqi import files
from cqi.errors import PolicyFormatError
from cqi.files import FileTooLarge, UnreadableFile, write_text
from cqi.policy.format import shown
from cqi.policy.tree_policy import TreePolicy

DEFAULT_MAX_BYTES = 64 * 2**20


def check_max_bytes(max_bytes: Any) -> int:
    """``max_bytes`` checked to be a positive integer (a caller's mistake is a ``ValueError``)."""
    if isinstance(max_bytes, bool) or not isinstance(max_bytes, int) or max_bytes < 1:
        raise ValueError(f"max_bytes must be a positive integer, got {max_bytes!r:.40}")
    return max_bytes


def open_regular(path: str | os.PathLike[str], max_bytes: int) -> IO[bytes]:
    """``path`` opened for reading in binary, if it is a regular file of at most ``max_bytes``
    bytes (:func:`cqi.files.open_regular`: no device or pipe is ever opened);
    ``PolicyFormatError`` otherwise. Readers must still cap what they read (see
    :func:`read_capped`)."""
    try:
        return files.open_regular(path, max_bytes)
    except FileTooLarge as e:
        raise PolicyFormatError(
            f"{path} holds {e.size} bytes, more than max_bytes={max_bytes}; pass a larger max_bytes to read it"
        ) from None
    except UnreadableFile as e:
        raise PolicyFormatError(str(e)) from None


def read_capped(handle: IO[bytes], max_bytes: int, what: str) -> bytes:
    """All of ``handle``'s remaining bytes, refusing (after reading at most ``max_bytes + 1``)
    a stream longer than ``max_bytes``."""
    try:
        data = handle.read(max_bytes + 1)
    except OSError as e:
        raise PolicyFormatError(f"cannot read {what}: {e.strerror or e}") from None
    if len(data) > max_bytes:
        raise PolicyFormatError(f"{what} holds more than max_bytes={max_bytes} bytes; pass a larger max_bytes")
    return data


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out = dict(pairs)
    if len(out) != len(pairs):
        seen: set[str] = set()
        for key, _ in pairs:
            if key in seen:
                raise PolicyFormatError(f"a JSON object has the key {shown(key)} twice")
            seen.add(key)
    return out


def parse_json(data: bytes, what: str) -> Any:
    """UTF-8 JSON text decoded, refusing objects with a repeated key; ``what`` names the source
    in error messages."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise PolicyFormatError(f"{what} is not UTF-8 text") from None
    try:
        return json.loads(text, object_pairs_hook=_unique_keys)
    except PolicyFormatError as e:
        raise PolicyFormatError(f"{what}: {e}") from None
    except (ValueError, RecursionError) as e:  # ValueError: bad JSON, or an int of too many digits
        raise PolicyFormatError(f"{what} is not valid JSON: {str(e)[:120]}") from None


def read_json(path: str | os.PathLike[str], *, max_bytes: int = DEFAULT_MAX_BYTES) -> Any:
    """The JSON value in the file ``path``, read under the rules of the module docstring (a
    regular file, at most ``max_bytes`` bytes, no repeated keys)."""
    check_max_bytes(max_bytes)
    with open_regular(path, max_bytes) as handle:
        data = read_capped(handle, max_bytes, str(path))
    return parse_json(data, str(path))


def save_policy(policy: TreePolicy, path: str | os.PathLike[str]) -> Path:
    """Write a policy as JSON (``format`` ``cqi.tree``, ``version`` 1), atomically: the text goes
    to a temporary file in the same folder, which replaces ``path`` once complete."""
    return write_text(path, json.dumps(policy.to_dict(), indent=1) + "\n")


def load_policy(path: str | os.PathLike[str], *, max_bytes: int = DEFAULT_MAX_BYTES) -> TreePolicy:
    """Read and validate a policy file; raises ``PolicyFormatError`` on anything malformed, on a
    path that is not a regular file, and on a file of more than ``max_bytes`` bytes (default
    64 MiB; see the module docstring)."""
    return TreePolicy.from_dict(read_json(path, max_bytes=max_bytes))
