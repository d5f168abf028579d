"""The studio on a large policy: how long ``cqi studio`` takes to start, ``GET /api/state``
(time and size of the reply), ``GET /`` asked while the state is being made, and the server's
peak memory. The server runs as a user runs it (``cqi studio FILE --port 0``, its own process).

    python benchmarks/large_policies.py complete 200001 big.json
    python benchmarks/studio_large.py big.json [--page-after 0.5]
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path


def fetch(url: str, timeout: float = 600) -> tuple[float, int, int]:
    """(seconds, status, bytes) of one GET."""
    start = time.perf_counter()
    with urllib.request.urlopen(url, timeout=timeout) as response:
        body = response.read()
        status = response.status
    return time.perf_counter() - start, status, len(body)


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
        results: dict[str, tuple[float, int, int]] = {}
        state = threading.Thread(target=lambda: results.update(state=fetch(url + "api/state")))
        state.start()
        time.sleep(args.page_after)
        results["page"] = fetch(url)
        state.join()
        for name, path in (("state", "GET /api/state"), ("page", f"GET / (asked {args.page_after} s later)")):
            seconds, status, size = results[name]
            print(f"{path}: {seconds:.2f} s, HTTP {status}, {size / 2**20:.2f} MiB")
        print(f"server peak memory: {peak_mib(server.pid):.0f} MiB")
    finally:
        server.terminate()
        server.wait(timeout=30)


if __name__ == "__main__":
    main()
