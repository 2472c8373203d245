#!/usr/bin/env python3
"""Writes the seed inputs of the `cargo fuzz` targets (fuzz/) into fuzz/seeds/TARGET/: one or two
valid requests of each wire format, in the layout each entry point of
`unidwm::server::fuzzing` reads (a flags byte, then the body). The fuzzer grows its corpus
from these; `cargo fuzz cmin` then keeps the inputs that add coverage (fuzz/corpus/).

Needs Pillow for the JPEG seeds (tools/requirements-proofs.txt):
    tools/.venv-proofs/bin/python tools/fuzz_seeds.py
"""

import base64
import io
import json
import struct
import zlib
from pathlib import Path

from PIL import Image

ROOT = Path(__file__).resolve().parent.parent
SEEDS = ROOT / "fuzz" / "seeds"


def png(w, h):
    raw = b"".join(b"\0" + bytes((x * 40 + y * 7) % 256 for x in range(w * 3)) for y in range(h))

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw))
            + chunk(b"IEND", b""))


def jpeg(w, h, **kw):
    img = Image.new("RGB", (w, h))
    img.putdata([((x * 30) % 256, (y * 50) % 256, 128) for y in range(h) for x in range(w)])
    out = io.BytesIO()
    img.save(out, "JPEG", quality=60, **kw)
    return out.getvalue()


def varint(n):
    out = b""
    n &= (1 << 64) - 1
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out += bytes([b | 0x80])
        else:
            return out + bytes([b])


def field(num, wire, payload):
    key = varint(num << 3 | wire)
    if wire == 2:
        return key + varint(len(payload)) + payload
    return key + payload


def text(num, s):
    return field(num, 2, s.encode() if isinstance(s, str) else s)


def param(key, value):
    """A map<string, InferParameter> entry."""
    if isinstance(value, bool):
        choice = field(1, 0, varint(int(value)))
    elif isinstance(value, int):
        choice = field(2, 0, varint(value))
    else:
        choice = text(3, value)
    return text(1, key) + field(2, 2, choice)


def tensor(name, datatype, shape, contents=b""):
    packed = b"".join(varint(d) for d in shape)
    body = text(1, name) + text(2, datatype) + field(3, 2, packed)
    if contents:
        body += field(5, 2, contents)
    return body


def grpc_request(inputs, raw=(), params=(), outputs=()):
    msg = text(1, "unidwm") + text(2, "1") + text(3, "req-1")
    for k, v in params:
        msg += field(4, 2, param(k, v))
    for t in inputs:
        msg += field(5, 2, t)
    for o in outputs:
        msg += field(6, 2, text(1, o))
    for r in raw:
        msg += text(7, r)
    return msg


def bytes_elements(*items):
    return b"".join(struct.pack("<I", len(i)) + i for i in items)


def write(target, name, data):
    d = SEEDS / target
    d.mkdir(parents=True, exist_ok=True)
    (d / name).write_bytes(data)


def main():
    pixels = bytes(range(12))
    ego = [0.5, 0.0, 0.1, 0.0]
    # OIP REST: JSON tensors (flags 0), and the binary extension (flags 1 + u16 header length).
    body = {
        "id": "a",
        "inputs": [
            {"name": "FRAMES", "datatype": "UINT8", "shape": [1, 1, 2, 2, 3], "data": list(pixels)},
            {"name": "EGO", "datatype": "FP32", "shape": [1, 4], "data": ego},
            {"name": "COMMAND", "datatype": "BYTES", "shape": [1], "data": ["left"]},
        ],
        "parameters": {"task": "predict", "horizon": 2, "steps": 1, "seed": 3},
        "outputs": [{"name": "TRAJECTORY", "parameters": {"binary_data": True}}],
    }
    write("oip_rest", "json", b"\0" + json.dumps(body).encode())
    binary = {
        "inputs": [
            {"name": "FRAMES", "datatype": "UINT8", "shape": [2, 1, 2, 2, 3],
             "parameters": {"binary_data_size": 24}},
            {"name": "EGO", "datatype": "FP32", "shape": [2, 1, 4],
             "parameters": {"binary_data_size": 32}},
            {"name": "COMMAND", "datatype": "BYTES", "shape": [2],
             "parameters": {"binary_data_size": 17}},
        ],
        "parameters": {"task": "reconstruct", "binary_data_output": True,
                       "sequence_id": 0},
    }
    header = json.dumps(binary).encode()
    tail = pixels * 2 + struct.pack("<8f", *(ego * 2)) + bytes_elements(b"left", b"right")
    write("oip_rest", "binary", b"\1" + struct.pack("<H", len(header)) + header + tail)

    # OIP gRPC: typed contents, and raw_input_contents.
    contents_u8 = field(4, 2, b"".join(varint(p) for p in pixels))
    contents_f32 = field(6, 2, struct.pack("<4f", *ego))
    write("oip_grpc", "contents", grpc_request(
        [tensor("FRAMES", "UINT8", [1, 1, 2, 2, 3], contents_u8),
         tensor("EGO", "FP32", [1, 4], contents_f32),
         tensor("COMMAND", "BYTES", [1], text(8, "straight"))],
        params=[("task", "plan"), ("steps", 2), ("seed", 1)], outputs=["TRAJECTORY"]))
    write("oip_grpc", "raw", grpc_request(
        [tensor("FRAMES", "UINT8", [1, 2, 2, 2, 3]),
         tensor("EGO", "FP32", [1, 2, 4]),
         tensor("COMMAND", "BYTES", [1])],
        raw=[pixels * 2, struct.pack("<8f", *(ego * 2)), bytes_elements(b"right")],
        params=[("task", "predict"), ("horizon", 1), ("sequence_start", True)]))

    # Task bodies: flags = task | kind << 2 | query << 4.
    frame = png(3, 2)
    b64 = base64.b64encode(frame).decode()
    task_json = {"frames": [b64, b64], "ego": {"velocity": [1.0, 0.0], "acceleration": [0.0, 0.0]},
                 "command": "left"}
    write("task_body", "json_plan", bytes([0 | 0 << 2 | 1 << 4]) + b"steps=2&seed=5\n"
          + json.dumps(task_json).encode())
    push = {"frame": b64, "ego": None, "command": None}
    write("task_body", "json_frame", bytes([0 | 1 << 2]) + json.dumps(push).encode())
    boundary = b"fuzzboundary"
    parts = b""
    for name, filename, data in [(b"frame", b"a.png", frame), (b"frame", b"b.jpg", jpeg(3, 2)),
                                 (b"ego", None, b'[{"velocity":[1,0]},{"velocity":[2,0]}]'),
                                 (b"command", None, b"right")]:
        disp = b'form-data; name="' + name + b'"'
        if filename:
            disp += b'; filename="' + filename + b'"'
        parts += b"--" + boundary + b"\r\nContent-Disposition: " + disp + b"\r\n\r\n" + data + b"\r\n"
    parts += b"--" + boundary + b"--\r\n"
    write("task_body", "multipart_predict", bytes([2 | 2 << 2 | 1 << 4]) + b"horizon=2&format=png\n"
          + parts)
    write("task_body", "multipart_reconstruct", bytes([1 | 2 << 2 | 1 << 4])
          + b"format=ply&min_conf=0.5\n" + parts)

    # Ego: the first byte (mod 4, plus 1) is the frame count.
    write("ego", "one", b"\0" + b'{"velocity": [1.5, -0.25], "acceleration": [0.0, 0.1]}')
    write("ego", "list", b"\1" + b'[{"velocity": [1, 0]}, {"acceleration": [0, 1e3]}]')
    write("ego", "null", b"\2null")

    # Images: PNG, baseline and progressive JPEG, a grey PNG with alpha.
    write("image", "rgb.png", png(5, 3))
    write("image", "baseline.jpg", jpeg(9, 7))
    write("image", "progressive.jpg", jpeg(17, 5, progressive=True))
    grey = io.BytesIO()
    Image.new("LA", (4, 4), (100, 200)).save(grey, "PNG")
    write("image", "grey_alpha.png", grey.getvalue())


if __name__ == "__main__":
    main()
