"""The studio on a large policy: how long ``cqi studio`` takes to start, ``GET /api/state``,
an edit (``POST /api/edit``, a leaf's action) and ``GET /api/download`` take (time and size of
each reply), ``GET /`` asked while each of them is being made, and the server's peak memory. The
server runs as a user runs it (``cqi studio FILE --port 0``, its own process).

    python benchmarks/large_policies.py complete 200001 big.json
    python benchmarks/studio_large.py big.json [--page-after 0.5]
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path


def fetch(url: str, body: dict | None = None, timeout: float = 600) -> tuple[float, int, int]:
    """(seconds, status, bytes) of one GET (or POST of ``body`` as JSON)."""
    data = None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(url, data=data, headers={"Content-Type": "application/json"})
    start = time.perf_counter()
    with urllib.request.urlopen(request, timeout=timeout) as response:
        payload = response.read()
        status = response.status
    return time.perf_counter() - start, status, len(payload)


def with_page(url: str, path: str, body: dict | None, after: float) -> dict[str, tuple[float, int, int]]:
    """``path`` requested, and ``GET /`` ``after`` seconds later, while it is being answered."""
    results: dict[str, tuple[float, int, int]] = {}
    heavy = threading.Thread(target=lambda: results.update(heavy=fetch(url + path, body)))
    heavy.start()
    time.sleep(after)
    results["page"] = fetch(url)
    heavy.join()
    return results


def last_leaf(policy: Path) -> int:
    nodes = json.loads(policy.read_text())["nodes"]
    return max(node["id"] for node in nodes if "feature" not in node)


def peak_mib(pid: int) -> float:
    """The peak resident memory of process ``pid`` so far (Linux: VmHWM)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("policy", type=Path)
    parser.add_argument("--page-after", type=float, default=0.5, help="seconds after the state request to ask for /")
    args = parser.parse_args()
    start = time.perf_counter()
    command = [sys.executable, "-m", "cqi", "studio", str(args.policy), "--port", "0"]
    server = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        first = server.stdout.readline()
        match = re.search(r"open (http://\S+/)", first)
        if not match:
            raise SystemExit(f"the studio did not start: {first}{server.stderr.read()}")
        url = match.group(1)
        print(f"started in {time.perf_counter() - start:.1f} s (peak {peak_mib(server.pid):.0f} MiB so far)")
        leaf = last_leaf(args.policy)
        edit = {"edit": "set_action", "node": leaf, "action": 1}
        for what, path, body in (
            ("GET /api/state", "api/state", None),
            (f"POST /api/edit (leaf {leaf})", "api/edit", edit),
            ("GET /api/download", "api/download", None),
        ):
            results = with_page(url, path, body, args.page_after)
            for name, label in (("heavy", what), ("page", f"  GET / asked {args.page_after} s later")):
                seconds, status, size = results[name]
                print(f"{label}: {seconds:.2f} s, HTTP {status}, {size / 2**20:.2f} MiB")
        print(f"server peak memory: {peak_mib(server.pid):.0f} MiB")
    finally:
        server.terminate()
        server.wait(timeout=30)


if __name__ == "__main__":
    main()
