"""How long a real client waits for the router while an attacker holds links half-open: the
router's own accept settings (``common/transport.py``) against Zenoh's defaults, taking
turns, on loopback.

    python benchmarks/bench_half_open.py [--seconds 15] [--rounds 1]

Each case starts a router, lets an attacker process hold its links (plain TCP that never
starts TLS, garbage, TLS finished with an actor certificate and then silence, or all three
as ``tests/test_security.py`` holds them), and opens a new client session every 0.3 s for
``--seconds``: the longest wait until the router answered it is the figure.
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common.credentials import Credentials, make_credentials  # noqa: E402
from common.transport import open_client  # noqa: E402

CASES = {  # name: links held, by kind
    "tcp": {"tcp": 200},
    "garbage": {"garbage": 200},
    "silent TLS": {"tls": 200},
    "mix": {"tcp": 64, "garbage": 8, "tls": 200},
}
ZENOH_DEFAULTS = {"accept_timeout": 10000, "accept_pending": 100}

ROUTER = textwrap.dedent("""
    import json, sys, time, zenoh
    from common.credentials import Credentials, read_access
    from common.transport import router_config
    from services.router.access_control import access_control
    folder, port, unicast = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
    creds = Credentials.load(folder, "router")
    cfg = router_config(f"tls/127.0.0.1:{port}", creds, access_control(read_access(folder)))
    for key, value in unicast.items():
        cfg.insert_json5(f"transport/unicast/{key}", json.dumps(value))
    session = zenoh.open(cfg)
    print("ready", flush=True)
    time.sleep(3600)
""")

ATTACKER = textwrap.dedent("""
    import json, socket, ssl, sys, threading, time
    folder, port, links = sys.argv[1], int(sys.argv[2]), json.loads(sys.argv[3])
    tls = ssl.create_default_context(cafile=f"{folder}/ca.pem")
    tls.check_hostname = False
    tls.load_cert_chain(f"{folder}/actors/a/actor.pem", f"{folder}/actors/a/actor.key")
    held = []
    def hold(kind):
        raw = socket.create_connection(("127.0.0.1", port), timeout=10)
        if kind == "garbage":
            raw.sendall(b"\\x16\\x03\\x01" + bytes(200))
        held.append(tls.wrap_socket(raw, server_hostname="localhost") if kind == "tls" else raw)
    threads = [threading.Thread(target=hold, args=(k,)) for k, n in links.items()
               for _ in range(n)]
    for t in threads: t.start()
    for t in threads: t.join()
    print("holding", len(held), flush=True)
    time.sleep(3600)
""")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def served_s(endpoint: str, creds: Credentials) -> float:
    t0 = time.monotonic()
    s = open_client(endpoint, creds, stop=lambda: time.monotonic() - t0 > 60)
    try:
        list(s.liveliness().get("cts/bench/alive/**", timeout=5.0))
    finally:
        s.close()
    return time.monotonic() - t0


def one_case(folder: Path, links: dict[str, int], unicast: dict, seconds: float) -> float:
    """The longest wait of a real client (s) while ``links`` are held."""
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    py = [sys.executable, "-c"]
    router = subprocess.Popen([*py, ROUTER, str(folder), str(port), json.dumps(unicast)],
                              cwd=ROOT, stdout=subprocess.PIPE, text=True)  # fmt: skip
    attacker = None
    try:
        assert router.stdout is not None and router.stdout.readline().strip() == "ready"
        observer = Credentials.load(folder, "observer")
        served_s(endpoint, observer)
        attacker = subprocess.Popen([*py, ATTACKER, str(folder), str(port), json.dumps(links)],
                                    cwd=ROOT, stdout=subprocess.PIPE, text=True)  # fmt: skip
        assert attacker.stdout is not None and attacker.stdout.readline().startswith("holding")
        waits, end = [], time.monotonic() + seconds
        while time.monotonic() < end:
            waits.append(served_s(endpoint, observer))
            time.sleep(0.3)
        return max(waits)
    finally:
        for p in (attacker, router):
            if p is not None:
                p.kill()
                p.wait()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=15.0, help="probing per case")
    parser.add_argument("--rounds", type=int, default=1)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = make_credentials(Path(tmp) / "credentials", actors=["a"])
        print(f"{'case':<12}{'links':>7}{'project s':>11}{'Zenoh s':>9}{'ratio':>7}")
        for _ in range(args.rounds):
            for name, links in CASES.items():
                ours = one_case(folder, links, {}, args.seconds)
                theirs = one_case(folder, links, ZENOH_DEFAULTS, args.seconds)
                print(f"{name:<12}{sum(links.values()):>7}{ours:>11.2f}{theirs:>9.2f}"
                      f"{theirs / ours:>7.2f}", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
