"""Drives a zima policy server with the unmodified `openpi-client` package.

usage: python openpi_client_check.py HOST PORT [API_KEY]

Checks: the metadata frame (observation_spec, action_shape), one request per response with
float32 actions of the announced shape and server timing, malformed requests answered with an
error (RuntimeError in the client) while the server keeps serving other clients, several
clients at once, /healthz, and the API key when one is given. Exits non-zero on any failure.
"""
import sys
import threading
import urllib.request

import numpy as np
from openpi_client import websocket_client_policy

host, port = sys.argv[1], int(sys.argv[2])
api_key = sys.argv[3] if len(sys.argv) > 3 else None


def observation(spec):
    obs = {}
    for key, s in spec.items():
        if s["dtype"] == "str":
            obs[key] = "pick up the red block"
        elif s["dtype"] == "uint8":
            obs[key] = np.random.randint(0, 255, size=tuple(s["shape"]), dtype=np.uint8)
        else:
            obs[key] = np.random.uniform(-1, 1, size=tuple(s["shape"])).astype(np.float32)
    return obs


def check(cond, msg):
    if not cond:
        print("FAIL:", msg)
        sys.exit(1)


client = websocket_client_policy.WebsocketClientPolicy(host=host, port=port, api_key=api_key)
meta = client.get_server_metadata()
check("observation_spec" in meta and "action_shape" in meta, f"metadata keys: {list(meta)}")
spec = meta["observation_spec"]
h, d = meta["action_shape"]
for key, s in spec.items():
    check(s["dtype"] in ("uint8", "float32", "str"), f"dtype of {key}: {s['dtype']}")

for _ in range(3):
    out = client.infer(observation(spec))
    acts = out["actions"]
    check(isinstance(acts, np.ndarray), f"actions type {type(acts)}")
    check(acts.shape == (h, d), f"actions shape {acts.shape} != {(h, d)}")
    check(acts.dtype == np.float32, f"actions dtype {acts.dtype}")
    check(np.all(np.isfinite(acts)), "non-finite actions")
    check(out["server_timing"]["infer_ms"] >= 0.0, "server timing")

# Several clients at once.
errors = []


def worker():
    try:
        c = websocket_client_policy.WebsocketClientPolicy(host=host, port=port, api_key=api_key)
        for _ in range(3):
            a = c.infer(observation(spec))["actions"]
            if a.shape != (h, d):
                errors.append(a.shape)
    except Exception as e:  # noqa: BLE001
        errors.append(repr(e))


threads = [threading.Thread(target=worker) for _ in range(4)]
for t in threads:
    t.start()
for t in threads:
    t.join()
check(not errors, f"concurrent clients: {errors}")

# A malformed request: wrong shape for the first array key → RuntimeError from the client.
bad = observation(spec)
array_keys = [k for k, s in spec.items() if s["dtype"] != "str"]
bad[array_keys[0]] = np.zeros((1, 2, 3), dtype=np.float32)
try:
    client.infer(bad)
    check(False, "malformed request was accepted")
except RuntimeError as e:
    check(array_keys[0] in str(e), f"error does not name the key: {e}")

# Missing key.
c2 = websocket_client_policy.WebsocketClientPolicy(host=host, port=port, api_key=api_key)
try:
    c2.infer({})
    check(False, "empty request was accepted")
except RuntimeError as e:
    check("missing observation key" in str(e), f"missing-key error: {e}")

# The server still serves new clients.
c3 = websocket_client_policy.WebsocketClientPolicy(host=host, port=port, api_key=api_key)
check(c3.infer(observation(spec))["actions"].shape == (h, d), "serving after errors")

with urllib.request.urlopen(f"http://{host}:{port}/healthz", timeout=5) as r:
    check(r.status == 200, f"healthz status {r.status}")

if api_key:
    try:
        websocket_client_policy.WebsocketClientPolicy(host=host, port=port, api_key="wrong")
        check(False, "wrong API key accepted")
    except Exception as e:  # noqa: BLE001
        check("401" in str(e), f"wrong key error: {e}")

print("openpi-client check passed")
