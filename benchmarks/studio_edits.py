"""Memory and time of many edits in the studio: the same leaf's action set back and forth through
``POST /api/edit`` (Starlette's test client, in this process), the resident memory (RSS) and the
time of every block of edits printed as it goes.

    python benchmarks/studio_edits.py run/policy.json [--edits 6000] [--every 1000] [--node 12] [--direct]

``--node`` is a leaf id (default: the last leaf); it takes its first two actions in turn.
``--direct``: the studio's own work only (the session's edit and the state reply's JSON, as the
handler makes them), without the test client's HTTP round trip through a thread.
"""

from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import cqi
from cqi.studio import create_app
from cqi.studio.app import reply
from cqi.studio.session import Edit

with warnings.catch_warnings():  # (this Starlette prefers httpx2 for its test client; httpx works)
    warnings.simplefilter("ignore")
    from starlette.testclient import TestClient


def rss_mib() -> float:
    """This process's resident memory (Linux: /proc/self/status)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("policy", type=Path)
    parser.add_argument("--edits", type=int, default=6000)
    parser.add_argument("--every", type=int, default=1000)
    parser.add_argument("--node", type=int, default=None)
    parser.add_argument("--direct", action="store_true", help="no HTTP: the session's edit and the state JSON")
    args = parser.parse_args()
    policy = cqi.load_policy(args.policy)
    leaves = [i for i in range(policy.n_nodes) if policy.feature[i] < 0]
    node = leaves[-1] if args.node is None else args.node
    names = policy.action_names[:2]
    app = create_app(args.policy)
    client = TestClient(app, base_url="http://127.0.0.1")
    assert client.get("/api/state").status_code == 200
    studio = app.state.studio

    def direct_edit(action: str) -> None:
        studio.session.apply(Edit("set_action", node, action))
        reply({"message": "", "state": studio.state()})

    how = "in process, no HTTP" if args.direct else "POST /api/edit through Starlette's test client"
    print(f"{args.policy}: {policy.n_nodes} nodes; leaf {node} set to {names[0]} and {names[1]} in turn ({how})")
    print(f"{'edits':>6}  {'RSS MiB':>8}  {'s per block':>11}")
    print(f"{0:>6}  {rss_mib():>8.0f}")
    start = time.perf_counter()
    current = policy.action_names[policy.action[node]]
    for i in range(1, args.edits + 1):
        new = names[1] if current == names[0] else names[0]
        if args.direct:
            direct_edit(new)
        else:
            answer = client.post("/api/edit", json={"edit": "set_action", "node": node, "action": new})
            assert answer.status_code == 200, answer.text
        current = new
        if i % args.every == 0:
            now = time.perf_counter()
            print(f"{i:>6}  {rss_mib():>8.0f}  {now - start:>11.2f}", flush=True)
            start = now


if __name__ == "__main__":
    main()
