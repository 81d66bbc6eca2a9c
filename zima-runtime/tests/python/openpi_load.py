"""Load on a zima policy server from many unmodified `openpi-client` clients at once.

usage: python openpi_load.py HOST PORT [--clients N] [--requests R] [--idle I] [--flood F]
                             [--oversize BYTES] [--timeout S]

Opens I raw TCP sockets that connect and never send, and F flooding connections that send
malformed frames (random bytes, text frames, and frames of --oversize bytes when given) and
reconnect after each close; meanwhile N `WebsocketClientPolicy` clients connect at once and
each sends R requests. Prints one JSON line:
{"clients", "requests", "req_per_s", "p50_ms", "p99_ms", "errors", "idle", "flood_closes",
 "flood_unanswered", "max_batch", "wall_s"}
and exits 0 when every valid request was answered with actions of the announced shape.
"""
import argparse
import json
import os
import socket
import sys
import threading
import time

import numpy as np
from openpi_client import websocket_client_policy
from websockets.sync.client import connect

ap = argparse.ArgumentParser()
ap.add_argument("host")
ap.add_argument("port", type=int)
ap.add_argument("--clients", type=int, default=100)
ap.add_argument("--requests", type=int, default=5)
ap.add_argument("--idle", type=int, default=0)
ap.add_argument("--flood", type=int, default=0)
ap.add_argument("--oversize", type=int, default=0)
ap.add_argument("--timeout", type=float, default=120.0)
args = ap.parse_args()


def observation(spec, rng):
    obs = {}
    for key, s in spec.items():
        if s["dtype"] == "str":
            obs[key] = "pick up the red block"
        elif s["dtype"] == "uint8":
            obs[key] = rng.integers(0, 255, size=tuple(s["shape"]), dtype=np.uint8)
        else:
            obs[key] = rng.uniform(-1, 1, size=tuple(s["shape"])).astype(np.float32)
    return obs


idle = []
for _ in range(args.idle):
    idle.append(socket.create_connection((args.host, args.port), timeout=5))

done = threading.Event()
lock = threading.Lock()
latencies, errors, batches = [], [], []
flood = {"closes": 0, "unanswered": 0}


def flooder(k):
    rng = np.random.default_rng(1000 + k)
    n = 0
    while not done.is_set():
        n += 1
        try:
            with connect(f"ws://{args.host}:{args.port}", max_size=None, open_timeout=10) as ws:
                ws.recv(timeout=10)  # metadata
                if args.oversize and n % 3 == 0:
                    ws.send(os.urandom(args.oversize))
                elif n % 3 == 1:
                    ws.send("not a msgpack frame")
                else:
                    ws.send(rng.bytes(int(rng.integers(1, 4096))))
                reply = ws.recv(timeout=10)
                with lock:
                    flood["closes" if isinstance(reply, str) else "unanswered"] += 1
        except Exception:  # noqa: BLE001 - the server closing on us is the expected outcome
            with lock:
                flood["closes"] += 1


def client(k, start):
    rng = np.random.default_rng(k)
    try:
        c = websocket_client_policy.WebsocketClientPolicy(host=args.host, port=args.port)
        meta = c.get_server_metadata()
        spec, shape = meta["observation_spec"], tuple(meta["action_shape"])
        start.wait()
        for _ in range(args.requests):
            t = time.perf_counter()
            out = c.infer(observation(spec, rng))
            dt = (time.perf_counter() - t) * 1e3
            acts = out["actions"]
            ok = acts.shape == shape and acts.dtype == np.float32 and np.all(np.isfinite(acts))
            with lock:
                if ok:
                    latencies.append(dt)
                    batches.append(int(out["server_timing"].get("batch", 1)))
                else:
                    errors.append(f"client {k}: actions {acts.shape} {acts.dtype}")
    except Exception as e:  # noqa: BLE001
        with lock:
            errors.append(f"client {k}: {e!r}")


flooders = [threading.Thread(target=flooder, args=(k,), daemon=True) for k in range(args.flood)]
for t in flooders:
    t.start()
start = threading.Event()
clients = [threading.Thread(target=client, args=(k, start), daemon=True) for k in range(args.clients)]
t0 = time.perf_counter()
for t in clients:
    t.start()
# every client connects first (all at once), then they all send
time.sleep(0.2)
start.set()
for t in clients:
    t.join(timeout=max(0.0, args.timeout - (time.perf_counter() - t0)))
wall = time.perf_counter() - t0
done.set()
for t in flooders:
    t.join(timeout=15)
stuck = sum(t.is_alive() for t in clients)
if stuck:
    errors.append(f"{stuck} clients still waiting after {args.timeout} s")
for s in idle:
    s.close()
lat = np.array(latencies) if latencies else np.array([float("nan")])
result = {
    "clients": args.clients,
    "requests": len(latencies),
    "req_per_s": len(latencies) / wall,
    "p50_ms": float(np.percentile(lat, 50)),
    "p99_ms": float(np.percentile(lat, 99)),
    "errors": len(errors),
    "idle": args.idle,
    "flood_closes": flood["closes"],
    "flood_unanswered": flood["unanswered"],
    "max_batch": max(batches) if batches else 0,
    "wall_s": wall,
}
for e in errors[:10]:
    print("error:", e, file=sys.stderr)
print(json.dumps(result))
sys.exit(0 if not errors and len(latencies) == args.clients * args.requests else 1)
