#!/usr/bin/env python3
"""A bounded soak of `unidwm serve` (issue 14): mixed valid and invalid load on loopback for a
given time, with the server's RSS sampled from /proc/PID/status.

Starts the server itself (the embedded model, free loopback ports) unless --url and --pid name
a running one. At the end it prints the requests by status class, every 5xx, and the RSS after
warm-up against the RSS at the end; it exits 1 if any request got a 5xx or a transport error,
or the end RSS is more than 10% above the post-warm-up RSS.

Standard library only:
    python3 tools/soak.py --minutes 20 [--binary target/release/unidwm] [--workers 4]
"""

import argparse
import base64
import collections
import http.client
import json
import os
import random
import struct
import subprocess
import sys
import threading
import time
import zlib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
IMAGES = ROOT / "tests" / "fixtures" / "images"
MODEL_H, MODEL_W = 64, 112


def png(w, h, rows=None):
    """A PNG of w x h (grey rows); with `rows`, only that many rows of data (truncated)."""
    raw = (b"\0" + bytes([128] * (w * 3))) * (h if rows is None else rows)

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw))
            + chunk(b"IEND", b""))


def jpeg_bomb():
    """rocket.jpg with its frame header declaring 60000 x 60000 pixels."""
    jpeg = bytearray((IMAGES / "rocket.jpg").read_bytes())
    assert jpeg[766:768] == b"\xff\xc0", "the fixture's SOF0 marker"
    jpeg[771:775] = struct.pack(">HH", 60000, 60000)
    return bytes(jpeg)


def multipart(parts):
    boundary = "soak%016x" % random.getrandbits(64)
    body = b""
    for name, filename, data in parts:
        disp = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename else "")
        body += f"--{boundary}\r\nContent-Disposition: {disp}\r\n\r\n".encode() + data + b"\r\n"
    body += f"--{boundary}--\r\n".encode()
    return body, f"multipart/form-data; boundary={boundary}"


def oip(inputs, parameters=None):
    body = {"inputs": inputs}
    if parameters:
        body["parameters"] = parameters
    return json.dumps(body).encode()


def frames_tensor(b, n, h, w, data=None):
    count = b * n * h * w * 3
    return {"name": "FRAMES", "datatype": "UINT8", "shape": [b, n, h, w, 3],
            "data": data if data is not None else [random.randrange(256) for _ in range(count)]}


def binary_bytes_command(shape):
    """The binary extension with a BYTES COMMAND of the given shape holding one element."""
    header = json.dumps({"inputs": [
        {"name": "FRAMES", "datatype": "UINT8", "shape": [1, 1, 2, 2, 3],
         "parameters": {"binary_data_size": 12}},
        {"name": "COMMAND", "datatype": "BYTES", "shape": shape,
         "parameters": {"binary_data_size": 8}},
    ]}).encode()
    return header + bytes(12) + struct.pack("<I", 4) + b"left", len(header)


def cases():
    """(name, weight, method, path, body, headers, expected statuses)."""
    astronaut = (IMAGES / "astronaut_224x384.png").read_bytes()
    rocket = (IMAGES / "rocket.jpg").read_bytes()
    small = png(MODEL_W, MODEL_H)
    b64 = base64.b64encode(small).decode()
    json_ct = {"Content-Type": "application/json"}
    out = []

    def add(name, weight, path, body, headers, expect):
        out.append((name, weight, "POST", path, body, headers, expect))

    body, ct = multipart([("frame", "a.png", astronaut), ("frame", "b.png", astronaut),
                          ("ego", None, b'{"velocity": [3, 0]}'), ("command", None, b"left")])
    add("plan multipart png", 4, "/v1/plan?steps=2&seed=1", body, {"Content-Type": ct}, {200})
    body, ct = multipart([("frame", "r.jpg", rocket), ("command", None, b"right")])
    add("plan multipart jpeg", 2, "/v1/plan", body, {"Content-Type": ct}, {200})
    add("plan json", 6, "/v1/plan", json.dumps({"frames": [b64, b64], "command": "straight"}).encode(),
        json_ct, {200})
    add("oip infer", 4, "/v2/models/unidwm/infer",
        oip([frames_tensor(2, 1, MODEL_H, MODEL_W)], {"task": "plan"}), json_ct, {200})
    add("reconstruct json", 1, "/v1/reconstruct",
        json.dumps({"frames": [b64]}).encode(), json_ct, {200})
    # Invalid: each has its 4xx.
    body, ct = multipart([("frame", "noise.png", os.urandom(2048))])
    add("bad image bytes", 2, "/v1/plan", body, {"Content-Type": ct}, {400})
    body, ct = multipart([("frame", "cut.png", png(64, 64, rows=10))])
    add("truncated png", 2, "/v1/plan", body, {"Content-Type": ct}, {400})
    body, ct = multipart([("frame", "bomb.jpg", jpeg_bomb())])
    add("jpeg bomb", 2, "/v1/plan", body, {"Content-Type": ct}, {422})
    body, ct = multipart([("frame", "bomb.png", png(60000, 60000, rows=0))])
    add("png bomb", 2, "/v1/plan", body, {"Content-Type": ct}, {422})
    add("wrong shape", 2, "/v2/models/unidwm/infer",
        oip([frames_tensor(1, 1, 2, 2, data=[0] * 11)]), json_ct, {400})
    add("huge declared B", 2, "/v2/models/unidwm/infer",
        oip([frames_tensor(10**15, 0, 1, 1, data=[])]), json_ct, {422})
    big = (1 << 62) + 2
    add("wrapping shape", 2, "/v2/models/unidwm/infer",
        oip([frames_tensor(1, 1, big, big, data=[0] * 12)]), json_ct, {422})
    body, n = binary_bytes_command([10**13])
    add("huge BYTES shape", 2, "/v2/models/unidwm/infer", body,
        {"Content-Type": "application/octet-stream", "Inference-Header-Content-Length": str(n)},
        {400})
    add("bad json", 2, "/v1/plan", b'{"frames": [', json_ct, {400})
    add("bad oip json", 2, "/v2/models/unidwm/infer", b"{not json", json_ct, {400})
    add("unknown field", 1, "/v1/plan", json.dumps({"frames": [b64], "speed": 3}).encode(),
        json_ct, {400})
    add("too many frames", 1, "/v1/plan", json.dumps({"frames": [b64] * 9}).encode(), json_ct, {422})
    return out


def rss_kib(pid):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise RuntimeError("no VmRSS")


def start_server(binary):
    proc = subprocess.Popen(
        [binary, "serve", "--addr", "127.0.0.1:0", "--grpc-addr", "127.0.0.1:0"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env={**os.environ, "RUST_LOG": "warn"})
    line = json.loads(proc.stdout.readline())
    assert line["event"] == "listening", line
    host, port = line["http"].rsplit(":", 1)
    deadline = time.time() + 180
    while time.time() < deadline:
        try:
            c = http.client.HTTPConnection(host, int(port), timeout=5)
            c.request("GET", "/health/ready")
            if c.getresponse().status == 200:
                return proc, host, int(port)
        except OSError:
            pass
        time.sleep(0.2)
    proc.kill()
    raise RuntimeError("the server was not ready within 180 s")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--minutes", type=float, default=20.0)
    p.add_argument("--warmup-minutes", type=float, default=3.0,
                   help="RSS is compared from the end of this (default 3)")
    p.add_argument("--workers", type=int, default=4)
    p.add_argument("--sample-s", type=float, default=5.0)
    p.add_argument("--binary", default=None,
                   help="unidwm binary (default: the newer of target/release and target/debug)")
    p.add_argument("--url", help="a running server (host:port), with --pid")
    p.add_argument("--pid", type=int)
    p.add_argument("--seed", type=int, default=1)
    args = p.parse_args()
    random.seed(args.seed)

    proc = None
    if args.url:
        host, port = args.url.replace("http://", "").rsplit(":", 1)
        port, pid = int(port), args.pid
    else:
        # The newer build: a stale release binary would soak old code.
        builds = [b for b in (ROOT / "target/release/unidwm", ROOT / "target/debug/unidwm")
                  if b.exists()]
        binary = args.binary or str(max(builds, key=lambda b: b.stat().st_mtime))
        proc, host, port = start_server(binary)
        pid = proc.pid
        print(f"soak: {binary} (pid {pid}) on {host}:{port}", flush=True)

    table = cases()
    weights = [c[1] for c in table]
    counts = collections.Counter()
    by_case = collections.defaultdict(collections.Counter)
    failures = []
    lock = threading.Lock()
    stop = time.time() + args.minutes * 60

    def worker(seed):
        rng = random.Random(seed)
        conn = None
        while time.time() < stop:
            name, _, method, path, body, headers, expect = rng.choices(table, weights)[0]
            try:
                if conn is None:
                    conn = http.client.HTTPConnection(host, port, timeout=120)
                conn.request(method, path, body=body, headers=headers)
                r = conn.getresponse()
                text = r.read()
                status = r.status
                if r.getheader("Connection", "").lower() == "close":
                    conn.close()
                    conn = None
            except (OSError, http.client.HTTPException) as e:
                status, text = None, str(e).encode()
                if conn is not None:
                    conn.close()
                conn = None
            with lock:
                cls = "error" if status is None else f"{status // 100}xx"
                counts[cls] += 1
                by_case[name][status] += 1
                if status is None or status >= 500 or status not in expect:
                    failures.append((name, status, text[:200]))

    threads = [threading.Thread(target=worker, args=(args.seed + i,), daemon=True)
               for i in range(args.workers)]
    start = time.time()
    for t in threads:
        t.start()
    samples = []
    while time.time() < stop:
        samples.append((time.time() - start, rss_kib(pid)))
        if len(samples) % 24 == 1:
            print(f"soak: t={samples[-1][0]:6.0f} s rss={samples[-1][1] / 1024:7.1f} MiB "
                  f"requests={sum(counts.values())}", flush=True)
        time.sleep(args.sample_s)
    for t in threads:
        t.join()
    samples.append((time.time() - start, rss_kib(pid)))
    if proc is not None:
        proc.terminate()
        proc.wait(timeout=60)

    warm = args.warmup_minutes * 60
    after = [r for t, r in samples if t >= warm] or [samples[-1][1]]
    warm_rss, end_rss, peak = after[0], samples[-1][1], max(after)
    growth = (end_rss - warm_rss) / warm_rss
    total = sum(counts.values())
    elapsed = time.time() - start
    print(f"\nsoak: {elapsed / 60:.1f} min, {total} requests ({total / elapsed:.1f}/s), "
          f"{args.workers} workers")
    print("by status class: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    for name, c in sorted(by_case.items()):
        print(f"  {name:20s} " + ", ".join(f"{k}: {v}" for k, v in sorted(c.items(), key=str)))
    fivexx = [f for f in failures if f[1] is None or f[1] >= 500]
    unexpected = [f for f in failures if f not in fivexx]
    print(f"5xx or transport errors: {len(fivexx)}")
    for f in fivexx[:10]:
        print(f"  {f}")
    print(f"other unexpected statuses: {len(unexpected)}")
    for f in unexpected[:10]:
        print(f"  {f}")
    print(f"RSS after warm-up ({args.warmup_minutes:g} min): {warm_rss / 1024:.1f} MiB; "
          f"peak after: {peak / 1024:.1f} MiB; at end: {end_rss / 1024:.1f} MiB "
          f"({growth * 100:+.1f}%)")
    ok = not fivexx and growth <= 0.10
    print("soak: " + ("HOLDS" if ok else "FAILS"))
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
