#!/usr/bin/env python3
"""A bounded soak of `unidwm serve` (issue 14): mixed valid and invalid load on loopback for a
given time, with the server's RSS sampled from /proc/PID/status.

Starts the server itself (the embedded model, free loopback ports) unless --url and --pid name
a running one. The mix: plans (multipart PNG / JPEG, JSON, a 4-frame `unidwm sim` sequence),
reconstructs, small predicts (horizon 1, few steps), HTTP sessions (open, several pushes,
close), gRPC `Drive` sessions (with `unidwm_client.grpc` when it imports, i.e. under the
client's venv; the output says when it does not), OIP REST infers, hand-made bad inputs with
their 4xx, and the fuzz corpus (`fuzz/corpus/{task_body,image,oip_rest}`, unframed as the fuzz
targets read them and sent to the matching routes: any 4xx, or 200 where the input happens to
be valid; never a 5xx).

`--rate R` sends R requests/s in all (each HTTP request and each gRPC push counts one), spread
over the workers; without it the workers send flat out. Per route it prints p50 / p99 latency
over the first `--latency-window-s` after warm-up and over the last. The server's pid (the
process listening on the HTTP port) must stay the same and alive for the whole run.

At the end it prints the requests by status class and by kind, every 5xx, the latencies,
process restarts, the RSS after warm-up (first / peak / last) and the heap in use
(`unidwm_heap_in_use_bytes`, median over the first latency window after warm-up and over the
last); it exits 1 if any request got a 5xx or a transport error, the server restarted or died,
the end RSS is more than 5% above the post-warm-up RSS, or the heap in use grew by more than 5%.

Standard library only (gRPC sessions need unidwm_client[grpc]):
    python3 tools/soak.py --minutes 20 [--binary target/release/unidwm] [--workers 4] [--rate 20]
"""

import argparse
import base64
import collections
import http.client
import json
import os
import random
import shutil
import struct
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse
import zlib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
IMAGES = ROOT / "tests" / "fixtures" / "images"
MODEL_H, MODEL_W = 64, 112

try:  # gRPC Drive sessions, under the client's venv (`pip install "unidwm-client[grpc]"`)
    from unidwm_client.grpc import GrpcClient
    from unidwm_client import UniDWMError
    GRPC_IMPORT_ERROR = None
except Exception as e:  # noqa: BLE001 (any import failure means: no gRPC sessions)
    GrpcClient = UniDWMError = None
    GRPC_IMPORT_ERROR = f"{type(e).__name__}: {e}"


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


def multipart(parts, boundary=None):
    boundary = boundary or "soak%016x" % random.getrandbits(64)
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


def sim_sequence(binary, seed):
    """A 4-frame `unidwm sim` sequence: ([PNG bytes], [ego status dict], command), or None."""
    if not binary:
        return None
    out = tempfile.mkdtemp(prefix="soak-sim-")
    try:
        subprocess.run([binary, "sim", "--seed", str(seed), "--out", out], check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=120)
        seq = json.loads((Path(out) / "sequence.json").read_text())
        frames = [(Path(out) / f).read_bytes() for f in seq["frames"]]
        return frames, seq["ego"], seq.get("command") or "unknown"
    except (OSError, subprocess.SubprocessError, ValueError, KeyError) as e:
        print(f"soak: no sim sequence ({e}); sessions use the fixture image", flush=True)
        return None
    finally:
        shutil.rmtree(out, ignore_errors=True)


def cases(sim=None, predict_steps=2):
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
    if sim is not None:
        frames, ego, command = sim
        add("plan sim 4 frames", 3, "/v1/plan", json.dumps({
            "frames": [base64.b64encode(f).decode() for f in frames], "ego": ego,
            "command": command}).encode(), json_ct, {200})
    add("oip infer", 4, "/v2/models/unidwm/infer",
        oip([frames_tensor(2, 1, MODEL_H, MODEL_W)], {"task": "plan"}), json_ct, {200})
    add("reconstruct json", 1, "/v1/reconstruct",
        json.dumps({"frames": [b64]}).encode(), json_ct, {200})
    body, ct = multipart([("frame", "r.jpg", rocket)])
    add("reconstruct multipart", 1, "/v1/reconstruct", body, {"Content-Type": ct}, {200})
    body, ct = multipart([("frame", "a.png", small), ("command", None, b"straight")])
    add("predict multipart", 2, f"/v1/predict?horizon=1&steps={predict_steps}&seed=3", body,
        {"Content-Type": ct}, {200})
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
    body, ct = multipart([("frame", "a.png", small)])
    add("predict horizon 17", 1, "/v1/predict?horizon=17", body, {"Content-Type": ct}, {422})
    return out


# The fuzz corpus, read as the fuzz targets read their inputs (src/server/fuzzing.rs).

FUZZ_BOUNDARY = "fuzzboundary"  # fuzzing::MULTIPART_BOUNDARY
URI_SAFE = "&=;/:?@!$'()*+,-._~%[]"  # kept as they are; everything else is percent-encoded
SESSION_ROUTE = "POST /v1/sessions/{id}/frames"


def corpus_task_body(data):
    """fuzzing::task_body: byte 0 picks the task (bits 0-1), the body kind (bits 2-3: JSON with
    `frames`, JSON with `frame`, multipart) and whether a query line comes first (bit 4).
    Returns (path or None for a session push, query, body, headers)."""
    flags, rest = (data[0], data[1:]) if data else (0, b"")
    task = {0: "plan", 3: "plan", 1: "reconstruct", 2: "predict"}[flags & 3]
    query = ""
    if flags & 16:
        end = rest.find(b"\n")
        end = len(rest) if end < 0 else end
        try:
            query = rest[:end].decode()
        except UnicodeDecodeError:
            query = ""  # as the target: a query that is not UTF-8 is none
        rest = rest[end + 1:]
        query = urllib.parse.quote(query, safe=URI_SAFE)
    kind = (flags >> 2) & 3
    if kind == 0:
        return f"/v1/{task}", query, rest, {"Content-Type": "application/json"}
    if kind == 1:  # JSON with `frame`: the session push's body
        return None, query, rest, {"Content-Type": "application/json"}
    return (f"/v1/{task}", query, rest,
            {"Content-Type": f"multipart/form-data; boundary={FUZZ_BOUNDARY}"})


def corpus_image(data):
    """fuzzing::image: the bytes as one frame of a plan."""
    body, ct = multipart([("frame", "corpus.bin", data)])
    return "/v1/plan", "", body, {"Content-Type": ct}


def corpus_oip_rest(data):
    """fuzzing::oip_rest: byte 0 says whether an Inference-Header-Content-Length header is sent
    (bit 0: the next two bytes, little-endian; bit 1: the next byte as its text)."""
    flags, rest = (data[0], data[1:]) if data else (0, b"")
    header = None
    if flags & 3 == 1 and len(rest) >= 2:
        header, rest = str(rest[0] | rest[1] << 8), rest[2:]
    elif flags & 3 in (2, 3) and rest:
        header, rest = (chr(rest[0]) if 0x21 <= rest[0] <= 0x7E else None), rest[1:]
    headers = {"Content-Type": "application/octet-stream" if header else "application/json"}
    if header:
        headers["Inference-Header-Content-Length"] = header
    return "/v2/models/unidwm/infer", "", rest, headers


CORPORA = {"task_body": corpus_task_body, "image": corpus_image, "oip_rest": corpus_oip_rest}


def load_corpus(root):
    """{corpus: [(file name, bytes)]} for the corpora present under `root`."""
    out = {}
    for name in CORPORA:
        d = Path(root) / name
        if d.is_dir():
            files = sorted(p for p in d.iterdir() if p.is_file())
            if files:
                out[name] = [(p.name, p.read_bytes()) for p in files]
    return out


def corpus_ok(status):
    return status == 200 or (status is not None and 400 <= status < 500)


# The server process: its RSS, and which process listens on its HTTP port.

def rss_kib(pid):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise RuntimeError("no VmRSS")


def heap_in_use(host, port):
    """The server's `unidwm_heap_in_use_bytes` gauge (bytes), or None where it has none."""
    try:
        c = http.client.HTTPConnection(host, int(port), timeout=10)
        c.request("GET", "/metrics")
        text = c.getresponse().read().decode()
        c.close()
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith("unidwm_heap_in_use_bytes "):
            return float(line.split()[1])
    return None


def window_median(samples, lo, hi):
    vals = sorted(v for t, v in samples if lo <= t < hi)
    return vals[len(vals) // 2] if vals else None


def start_time(pid):
    """The process's start time (clock ticks after boot), or None if it is gone or a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return None if fields[0] in ("Z", "X") else int(fields[19])


def listener_pid(port):
    """The pid of the process with a listening TCP socket on `port` (any address), or None."""
    inodes = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            with open(table) as f:
                next(f)
                for line in f:
                    cols = line.split()
                    if cols[3] == "0A" and int(cols[1].rsplit(":", 1)[1], 16) == port:
                        inodes.add(f"socket:[{cols[9]}]")
        except OSError:
            pass
    if not inodes:
        return None
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            for fd in os.listdir(f"/proc/{entry}/fd"):
                if os.readlink(f"/proc/{entry}/fd/{fd}") in inodes:
                    return int(entry)
        except OSError:
            continue
    return None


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
                return proc, host, int(port), line.get("grpc")
        except OSError:
            pass
        time.sleep(0.2)
    proc.kill()
    raise RuntimeError("the server was not ready within 180 s")


class Pacer:
    """Hands out send times `rate` per second from `start`, to all workers together; with no
    rate, now. A schedule more than 1 s behind starts again from now (the missed slots are
    counted), so a stall does not turn into a burst."""

    def __init__(self, rate, start):
        self.rate, self.t, self.lock, self.missed = rate, start, threading.Lock(), 0

    def wait(self, stop):
        if not self.rate:
            return time.time() < stop
        with self.lock:
            now = time.time()
            if self.t < now - 1.0:
                self.missed += int((now - self.t) * self.rate)
                self.t = now
            at = self.t
            self.t += 1.0 / self.rate
        if at >= stop:
            return False
        delay = at - time.time()
        if delay > 0:
            time.sleep(delay)
        return True


def percentile(sorted_values, p):
    """Nearest rank of ascending values, p in 0..1."""
    i = round((len(sorted_values) - 1) * p)
    return sorted_values[min(i, len(sorted_values) - 1)]


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--minutes", type=float, default=20.0,
                   help="the whole run, warm-up included (default 20)")
    p.add_argument("--warmup-minutes", type=float, default=3.0,
                   help="RSS and the first latency window are taken from the end of this (default 3)")
    p.add_argument("--workers", type=int, default=4)
    p.add_argument("--rate", type=float, default=0.0,
                   help="requests/s of the whole mix, steady, spread over the workers (each HTTP "
                        "request and gRPC push counts one); default 0: flat out")
    p.add_argument("--max-requests", type=int, default=1_000_000,
                   help="stop after this many requests even before --minutes (default 1000000)")
    p.add_argument("--latency-window-s", type=float, default=120.0,
                   help="p50 / p99 per route over this long after warm-up and at the end (default 120)")
    p.add_argument("--session-pushes", type=int, default=4,
                   help="frames pushed per HTTP or gRPC session (default 4)")
    p.add_argument("--predict-steps", type=int, default=2,
                   help="frame DiT steps of the predicts, horizon 1 (default 2)")
    p.add_argument("--corpus", default=str(ROOT / "fuzz" / "corpus"),
                   help="fuzz corpus root with task_body/ image/ oip_rest/ ('' for none)")
    p.add_argument("--no-grpc", action="store_true", help="no gRPC Drive sessions")
    p.add_argument("--sim-seed", type=int, default=7,
                   help="seed of the `unidwm sim` sequence for sessions and 4-frame plans")
    p.add_argument("--sample-s", type=float, default=5.0)
    p.add_argument("--rss-log", help="write every RSS sample here (CSV: seconds, KiB)")
    p.add_argument("--binary", default=None,
                   help="unidwm binary (default: the newer of target/release and target/debug)")
    p.add_argument("--url", help="a running server (host:port), with --pid")
    p.add_argument("--grpc-url", help="its gRPC address (host:port), with --url")
    p.add_argument("--pid", type=int)
    p.add_argument("--seed", type=int, default=1)
    args = p.parse_args()
    random.seed(args.seed)

    proc = None
    binary = args.binary
    if args.url:
        host, port = args.url.replace("http://", "").rsplit(":", 1)
        port, pid = int(port), args.pid
        grpc_addr = args.grpc_url
        if pid is None:
            pid = listener_pid(port)
            print(f"soak: no --pid; pid {pid} listens on port {port}", flush=True)
    else:
        # The newer build: a stale release binary would soak old code.
        builds = [b for b in (ROOT / "target/release/unidwm", ROOT / "target/debug/unidwm")
                  if b.exists()]
        binary = binary or str(max(builds, key=lambda b: b.stat().st_mtime))
        proc, host, port, grpc_addr = start_server(binary)
        pid = proc.pid
        print(f"soak: {binary} (pid {pid}) on {host}:{port}, gRPC {grpc_addr}", flush=True)

    sim = sim_sequence(binary, args.sim_seed)
    if sim is None:
        astronaut = (IMAGES / "astronaut_224x384.png").read_bytes()
        sim = ([astronaut] * 4, [{"velocity": [3.0, 0.0], "acceleration": [0.0, 0.0]}] * 4, "left")
        table = cases(None, args.predict_steps)
    else:
        table = cases(sim, args.predict_steps)
    frames, egos, command = sim

    # Scenarios: (name, weight, kind, detail); kind "case" is one request of `table`.
    scenarios = [(c[0], c[1], "case", c) for c in table]
    scenarios.append(("http session", 2, "http_session", None))
    if args.no_grpc:
        print("soak: gRPC Drive sessions off (--no-grpc)", flush=True)
    elif GrpcClient is None:
        print(f"soak: gRPC Drive sessions NOT run: unidwm_client.grpc does not import under "
              f"{sys.executable} ({GRPC_IMPORT_ERROR}); run with the client's venv for them",
              flush=True)
    elif not grpc_addr:
        print("soak: gRPC Drive sessions NOT run: no gRPC address (--grpc-url)", flush=True)
    else:
        scenarios.append(("grpc session", 2, "grpc_session", None))
        print(f"soak: gRPC Drive sessions via unidwm_client.grpc on {grpc_addr}", flush=True)
    corpus = load_corpus(args.corpus) if args.corpus else {}
    for name, weight in (("task_body", 4), ("image", 2), ("oip_rest", 2)):
        if name in corpus:
            scenarios.append((f"corpus {name}", weight, "corpus", name))
    print("soak: fuzz corpus " + (", ".join(f"{k} {len(v)} files" for k, v in corpus.items())
                                  or "none") + f" ({args.corpus or 'off'})", flush=True)
    weights = [s[1] for s in scenarios]

    counts = collections.Counter()
    by_case = collections.defaultdict(collections.Counter)
    latencies = []  # (t since start, route, status class, seconds)
    failures = []  # (name, status, response text, request)
    lock = threading.Lock()
    start = time.time()
    stop = start + args.minutes * 60
    pacer = Pacer(args.rate, start)
    sent = [0]

    def record(name, route, status, seconds, text, request, expect):
        with lock:
            cls = "error" if status is None else f"{status // 100}xx"
            counts[cls] += 1
            by_case[name][status] += 1
            latencies.append((time.time() - start, route, cls, seconds))
            ok = corpus_ok(status) if expect == "corpus" else status in expect
            if status is None or status >= 500 or not ok:
                failures.append((name, status, text[:300], request))

    def take_slot():
        with lock:
            if sent[0] >= args.max_requests:
                return False
            sent[0] += 1
        return pacer.wait(stop)

    class Http:
        """One keep-alive connection per worker."""

        def __init__(self):
            self.conn = None

        def send(self, name, route, method, path, body, headers, expect, note=""):
            """One paced request; (status, body) or None when the run is over."""
            if not take_slot():
                return None
            t = time.time()
            try:
                if self.conn is None:
                    self.conn = http.client.HTTPConnection(host, port, timeout=120)
                self.conn.request(method, path, body=body, headers=headers)
                r = self.conn.getresponse()
                text = r.read()
                status = r.status
                if r.getheader("Connection", "").lower() == "close":
                    self.conn.close()
                    self.conn = None
            except (OSError, http.client.HTTPException) as e:
                status, text = None, f"{type(e).__name__}: {e}".encode()
                if self.conn is not None:
                    self.conn.close()
                self.conn = None
            seconds = time.time() - t
            request = f"{method} {path} ({len(body or b'')} B body{note})"
            record(name, route, status, seconds, text, request, expect)
            return status, text

    def push_form(i):
        body, ct = multipart([("frame", f"frame{i}.png", frames[i % len(frames)]),
                              ("ego", None, json.dumps(egos[i % len(egos)]).encode())])
        return body, {"Content-Type": ct}

    def http_session(h, rng):
        r = h.send("http session open", "POST /v1/sessions", "POST", "/v1/sessions",
                   json.dumps({"command": command}).encode(),
                   {"Content-Type": "application/json"}, {201})
        if r is None or r[0] != 201:
            return
        sid = json.loads(r[1])["session_id"]
        for i in range(args.session_pushes):
            body, headers = push_form(i)
            r = h.send("http session push", SESSION_ROUTE, "POST",
                       f"/v1/sessions/{sid}/frames?steps=2&seed={rng.randrange(1000)}",
                       body, headers, {200})
            if r is None or r[0] != 200:
                break
        # Closed even when the run ended meanwhile (one request past the end at most).
        take_slot()
        t = time.time()
        try:
            if h.conn is None:
                h.conn = http.client.HTTPConnection(host, port, timeout=120)
            h.conn.request("DELETE", f"/v1/sessions/{sid}")
            resp = h.conn.getresponse()
            text, status = resp.read(), resp.status
        except (OSError, http.client.HTTPException) as e:
            status, text = None, f"{type(e).__name__}: {e}".encode()
            h.conn = None
        record("http session close", "DELETE /v1/sessions/{id}", status, time.time() - t, text,
               f"DELETE /v1/sessions/{sid}", {204})

    def grpc_session(g, rng):
        s = g.session(command=command, replay=False)  # replay would hide a restart
        try:
            for i in range(args.session_pushes):
                if not take_slot():
                    return
                t = time.time()
                try:
                    s.push(frames[i % len(frames)], ego=egos[i % len(egos)], steps=2,
                           seed=rng.randrange(1, 1000))
                    status, text = 200, b""
                except UniDWMError as e:
                    code = getattr(e, "code", None)
                    # UNAVAILABLE: the connection failed, a transport error as over HTTP.
                    status = None if code is not None and code.name == "UNAVAILABLE" else e.status
                    text = f"{getattr(code, 'name', '')} {e}".encode()
                except Exception as e:  # noqa: BLE001 (grpc raises more than RpcError)
                    status, text = None, f"{type(e).__name__}: {e}".encode()
                record("grpc session push", "gRPC Drive push", status, time.time() - t, text,
                       f"Drive push {i} of a session", {200})
                if status != 200:
                    return
        finally:
            s.close()

    def corpus_request(h, rng, corpus_name, state):
        fname, data = rng.choice(corpus[corpus_name])
        path, query, body, headers = CORPORA[corpus_name](data)
        note = f", corpus {corpus_name}/{fname}"
        if path is None:  # a session push body
            if state.get("sid") is None:
                r = h.send("corpus session open", "POST /v1/sessions", "POST", "/v1/sessions",
                           b'{"ttl_s": 600}', {"Content-Type": "application/json"}, {201})
                if r is None or r[0] != 201:
                    return
                state["sid"] = json.loads(r[1])["session_id"]
            path, route = f"/v1/sessions/{state['sid']}/frames", SESSION_ROUTE
        else:
            route = f"POST {path}"
        r = h.send(f"corpus {corpus_name}", route, "POST", path + (f"?{query}" if query else ""),
                   body, headers, "corpus", note)
        if r is not None and r[0] == 404 and b'"session"' in r[1]:
            state["sid"] = None  # evicted: a new one next time

    def worker(seed):
        rng = random.Random(seed)
        h = Http()
        g = GrpcClient(grpc_addr, timeout=120) if any(s[2] == "grpc_session" for s in scenarios) else None
        state = {}
        try:
            while time.time() < stop and sent[0] < args.max_requests:
                name, _, kind, detail = rng.choices(scenarios, weights)[0]
                if kind == "case":
                    _, _, method, path, body, headers, expect = detail
                    h.send(name, f"{method} {path.split('?')[0]}", method, path, body, headers,
                           expect)
                elif kind == "http_session":
                    http_session(h, rng)
                elif kind == "grpc_session":
                    grpc_session(g, rng)
                else:
                    corpus_request(h, rng, detail, state)
        finally:
            if state.get("sid"):
                try:
                    c = http.client.HTTPConnection(host, port, timeout=30)
                    c.request("DELETE", f"/v1/sessions/{state['sid']}")
                    c.getresponse().read()
                except (OSError, http.client.HTTPException):
                    pass
            if g is not None:
                g.close()

    threads = [threading.Thread(target=worker, args=(args.seed + i,), daemon=True)
               for i in range(args.workers)]
    for t in threads:
        t.start()

    # The server's identity: the process listening on the HTTP port, and its start time.
    identity = (pid, start_time(pid))
    identities = [identity]
    down_samples = 0
    samples = []

    def sample():
        nonlocal down_samples
        now = listener_pid(port)
        alive = start_time(pid) == identity[1] and identity[1] is not None
        if proc is not None and proc.poll() is not None:
            alive = False
        ident = (now, start_time(now)) if now is not None else None
        if ident is not None and ident[1] is not None and ident != identities[-1]:
            identities.append(ident)
            print(f"soak: RESTART: pid {ident[0]} now listens on port {port} "
                  f"(was {identities[-2][0]})", flush=True)
        if not alive or ident is None:
            down_samples += 1
        current = identities[-1][0]
        try:
            samples.append((time.time() - start, rss_kib(current)))
        except (OSError, RuntimeError):
            pass
        heap = heap_in_use(host, port)
        if heap is not None:
            heap_samples.append((time.time() - start, heap))
        return alive

    heap_samples = []
    was_alive = True
    while time.time() < stop and any(t.is_alive() for t in threads):
        alive = sample()
        if alive != was_alive:
            print(f"soak: t={time.time() - start:6.0f} s: server pid {pid} is "
                  + ("alive again" if alive else "NOT alive"), flush=True)
            was_alive = alive
        if len(samples) % 24 == 1:
            print(f"soak: t={samples[-1][0]:6.0f} s rss={samples[-1][1] / 1024:7.1f} MiB "
                  f"requests={sum(counts.values())}", flush=True)
        time.sleep(min(args.sample_s, max(0.0, stop - time.time())))
    for t in threads:
        t.join(timeout=180)
    alive_at_end = sample()
    elapsed = time.time() - start
    if proc is not None:
        proc.terminate()
        proc.wait(timeout=60)

    if args.rss_log:
        with open(args.rss_log, "w") as f:
            f.write("seconds,rss_kib\n" + "".join(f"{t:.1f},{r}\n" for t, r in samples))
    warm = args.warmup_minutes * 60
    after = [r for t, r in samples if t >= warm] or [samples[-1][1]]
    warm_rss, end_rss, peak = after[0], samples[-1][1], max(after)
    growth = (end_rss - warm_rss) / warm_rss
    total = sum(counts.values())
    print(f"\nsoak: {elapsed / 60:.1f} min, {total} requests ({total / elapsed:.1f}/s), "
          f"{args.workers} workers" + (f", target {args.rate:g}/s" if args.rate else ", flat out"))
    if args.rate:
        measured = [t for t, *_ in latencies if t >= warm] if elapsed > warm else []
        span = elapsed - warm
        if measured and span > 0:
            print(f"rate after warm-up: {len(measured) / span:.1f}/s; slots missed "
                  f"(schedule over 1 s behind): {pacer.missed}")
    print("by status class: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    for name, c in sorted(by_case.items()):
        print(f"  {name:22s} " + ", ".join(f"{k}: {v}" for k, v in sorted(c.items(), key=str)))
    fivexx = [f for f in failures if f[1] is None or f[1] >= 500]
    unexpected = [f for f in failures if f not in fivexx]
    print(f"5xx or transport errors: {len(fivexx)} "
          f"({sum(1 for f in fivexx if f[1] is None)} transport errors)")
    for f in fivexx[:10]:
        print(f"  {f}")
    print(f"other unexpected statuses: {len(unexpected)}")
    for f in unexpected[:10]:
        print(f"  {f}")

    win = args.latency_window_s
    windows = [(f"start: {win:g} s after warm-up", warm, warm + win),
               (f"end: last {win:g} s", elapsed - win, elapsed)]
    print("latency per route (ms), 2xx and 4xx apart:")
    print(f"  {'route':34s} {'class':5s}" + "".join(
        f" | {label:>22s}" for label, *_ in windows))
    print(f"  {'':34s} {'':5s}" + " | {:>6s} {:>7s} {:>7s}".format("n", "p50", "p99") * 2)
    keys = sorted({(r, c) for _, r, c, _ in latencies})
    for route, cls in keys:
        row = f"  {route:34s} {cls:5s}"
        for _, lo, hi in windows:
            vals = sorted(s for t, r, c, s in latencies if r == route and c == cls and lo <= t < hi)
            row += (f" | {len(vals):6d} {percentile(vals, .5) * 1e3:7.1f} "
                    f"{percentile(vals, .99) * 1e3:7.1f}" if vals else f" | {0:6d} {'-':>7s} {'-':>7s}")
        print(row)

    restarts = len(identities) - 1
    print(f"server process: pid {pid}; restarts {restarts}; samples with the server down "
          f"{down_samples}; alive at the end: {'yes' if alive_at_end else 'NO'}")
    print(f"RSS after warm-up ({args.warmup_minutes:g} min): {warm_rss / 1024:.1f} MiB; "
          f"peak after: {peak / 1024:.1f} MiB; at end: {end_rss / 1024:.1f} MiB "
          f"({growth * 100:+.1f}%)")
    # The leak check: the heap the server holds (what it allocated and has not freed), median
    # over the first latency window after warm-up against the last. Resident memory also
    # rises with each new peak of concurrent work, as the allocator keeps what it freed.
    heap_growth = None
    first = window_median(heap_samples, warm, warm + win)
    last = window_median(heap_samples, elapsed - win, elapsed + 1)
    if first and last:
        heap_growth = (last - first) / first
        print(f"heap in use (median over {win:g} s): {first / 2**20:.1f} MiB after warm-up, "
              f"{last / 2**20:.1f} MiB at the end ({heap_growth * 100:+.1f}%)")
    else:
        print("heap in use: the server reports no unidwm_heap_in_use_bytes")
    ok = (not fivexx and growth <= 0.05 and restarts == 0 and down_samples == 0
          and alive_at_end and (heap_growth is None or heap_growth <= 0.05))
    print("soak: " + ("HOLDS" if ok else "FAILS"))
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
