"""Hostile input against a live tiny teacher: generated binary frames and JSON bodies, over HTTP
and zenoh, and the histogram of what came back.

    .venv/bin/python benchmarks/hostile_input.py --n 3000            # HTTP, ~1-2 min on 2 cores
    .venv/bin/python benchmarks/hostile_input.py --n 3000 --zenoh 500

Every input is generated from (seed, index) alone, so a failure is reproduced by its index. The
kinds (`KINDS`) are what an attacker or a broken client sends: valid frames with random bytes
flipped, frames cut anywhere, header lengths that lie, deeply nested header JSON, answer lengths
that are negative, unsigned, overflowing or floats, answer tensors of the wrong dtype or shape,
wrong magic / version / kind, a safetensors section that lies, header fields of the wrong type,
image bytes that are not images, decompression bombs and PNGs claiming huge sizes, and the same
families as JSON bodies. What must hold: only 4xx, or 200 where a mutation stays valid; never a
5xx or a dropped connection; and a valid request is still answered afterwards.

`tests/test_hostile_input.py` runs a few hundred of these against a live teacher (this module at
its smallest size); this script runs thousands and prints the status histogram per kind, then a
`SUMMARY` line.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import contextlib
import functools
import hashlib
import io
import json
import struct
import sys
import tempfile
import time
import zlib
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image
from safetensors.numpy import save as st_save

BINARY, JSON = "application/vnd.sopd.frame", "application/json"
PREFIX = struct.Struct("<4sHBBI")  # magic, version, kind, flags, header length (docs/WIRE.md)
TEXTS = ["Where should the robot go?", "Is the hallway clear?", "x", "Describe the scene in one word."]


@dataclass(frozen=True)
class Hostile:
    kind: str
    index: int
    content_type: str
    body: bytes


# ---- valid parts, written from the documented layout (not with protocol.codec) ----------------


def sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def png(rng: np.random.Generator) -> bytes:
    h, w = (int(x) for x in rng.integers(8, 40, 2))
    buf = io.BytesIO()
    Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)).save(buf, "PNG")
    return buf.getvalue()


def bomb_png(width: int, height: int) -> bytes:
    """A 1x1 PNG whose IHDR declares width x height (CRC fixed)."""
    buf = io.BytesIO()
    Image.new("RGB", (1, 1)).save(buf, "PNG")
    data = bytearray(buf.getvalue())
    struct.pack_into(">II", data, 16, width, height)
    struct.pack_into(">I", data, 29, zlib.crc32(bytes(data[12:29])) & 0xFFFFFFFF)
    return bytes(data)


@functools.cache
def real_bomb() -> bytes:
    """A real 8000x8000 image of one colour: 64M pixels in a few KB (built once: ~0.7 s)."""
    buf = io.BytesIO()
    Image.new("L", (8000, 8000)).save(buf, "PNG", optimize=True)
    return buf.getvalue()


def frame(header: dict | bytes, tensors: dict[str, np.ndarray], *, magic=b"SOPD", version=1, kind=1, head_len: int | None = None) -> bytes:
    head = header if isinstance(header, bytes) else json.dumps(header).encode()
    body = st_save({k: np.ascontiguousarray(v) for k, v in tensors.items()}) if tensors else b""
    return PREFIX.pack(magic, version, kind, 0, len(head) if head_len is None else head_len) + head + body


def request_parts(rng: np.random.Generator, images: int | None = None) -> tuple[dict, dict[str, np.ndarray], list[bytes]]:
    """A valid score request: (header, tensors, image bytes)."""
    n_images = int(rng.integers(0, 2)) if images is None else images
    blobs = [png(rng) for _ in range(n_images)]
    text = TEXTS[int(rng.integers(len(TEXTS)))]
    content = [{"type": "image", "sha256": sha(b)} for b in blobs] + [{"type": "text", "text": text}] if blobs else text
    answers = [rng.integers(5, 200, int(rng.integers(1, 7))).tolist() for _ in range(int(rng.integers(1, 4)))]
    header = {"version": 1, "request_id": "hostile", "messages": [{"role": "user", "content": content}], "images": [sha(b) for b in blobs],
              "temperature": 1.0, "top_k": 4, "logprobs_dtype": "float32"}
    tensors = {"answers": np.asarray([t for a in answers for t in a], dtype=np.int32),
               "answer_lengths": np.asarray([len(a) for a in answers], dtype=np.int32)}
    for i, b in enumerate(blobs):
        tensors[f"image.{i}"] = np.frombuffer(b, dtype=np.uint8)
    return header, tensors, blobs


def valid_frame(rng: np.random.Generator) -> bytes:
    header, tensors, _ = request_parts(rng)
    return frame(header, tensors)


def json_request(rng: np.random.Generator) -> dict:
    header, tensors, blobs = request_parts(rng)
    lengths, flat = tensors["answer_lengths"].tolist(), tensors["answers"].tolist()
    edges = np.cumsum([0, *lengths])
    return {**{k: v for k, v in header.items() if k != "images"}, "answers": [flat[a:b] for a, b in zip(edges[:-1], edges[1:])],
            "images": [{"sha256": sha(b), "data": base64.b64encode(b).decode()} for b in blobs]}


def nested(rng: np.random.Generator, depth: int) -> str:
    """JSON text nested `depth` deep: lists, objects or a mix."""
    style = int(rng.integers(3))
    if style == 0:
        return "[" * depth + "]" * depth
    if style == 1:
        return '{"a":' * depth + "1" + "}" * depth
    return '[{"a":' * (depth // 2) + "0" + "}]" * (depth // 2)


# ---- the kinds -----------------------------------------------------------------------------


def mutated(rng):
    body = bytearray(valid_frame(rng))
    for pos in rng.integers(0, len(body), int(rng.integers(1, 9))):
        body[pos] = int(rng.integers(256))
    return BINARY, bytes(body)


def truncated(rng):
    body = valid_frame(rng)
    return BINARY, body[: int(rng.integers(0, len(body)))]


def lying_header_length(rng):
    header, tensors, _ = request_parts(rng)
    true = len(json.dumps(header).encode())
    lie = int(rng.choice([0, 1, true - 1, true + 1, true + 1000, 2**31, 2**32 - 1, int(rng.integers(0, 2**32))]))
    return BINARY, frame(header, tensors, head_len=lie)


def nested_header(rng):
    depth = int(rng.choice([50, 500, 1000, 5000, 100_000]))
    _, tensors, _ = request_parts(rng, images=0)
    if rng.random() < 0.5:
        head = nested(rng, depth).encode()  # the whole header
    else:  # a valid header with one field nested deep
        field = str(rng.choice(["messages", "request_id", "temperature", "images", "extra"]))
        head = json.dumps({"version": 1, "messages": [{"role": "user", "content": "x"}], "temperature": 1.0, "top_k": 4}).encode()
        head = head[:-1] + f', "{field}": {nested(rng, depth)}}}'.encode()
    return BINARY, frame(head, tensors)


def bad_answer_lengths(rng):
    header, tensors, _ = request_parts(rng, images=0)
    n = tensors["answers"].shape[0]
    dtype = rng.choice(["int64", "uint64", "uint32", "int8", "float32", "float64", "int32"])
    choices = [[-1, n + 1], [2**63 - 1, 2**63 - 1, n + 2], [2**64 - 1], [2**63, 2**63, n], [0] * 5 + [n], [n, 0, -0], [3.5, n - 3.5],
               [float("nan")], [float("inf")], [n] * 1000, [2**31 - 1, 2**31 - 1, n + 2], []]
    values = choices[int(rng.integers(len(choices)))]
    with np.errstate(all="ignore"):
        try:
            arr = np.asarray(values, dtype=np.float64).astype(dtype) if values else np.zeros(0, dtype=dtype)
        except (OverflowError, ValueError):
            arr = np.asarray([n], dtype=dtype)
    tensors["answer_lengths"] = arr
    return BINARY, frame(header, tensors)


def bad_answer_tensor(rng):
    header, tensors, _ = request_parts(rng, images=0)
    ids = tensors["answers"]
    variant = int(rng.integers(7))
    tensors["answers"] = [ids.astype(np.float32), ids.astype(np.uint64) + np.uint64(2**63), ids.reshape(1, -1).repeat(2, 0),
                          ids.astype(np.int64) - 2**40, ids.astype(np.bool_), np.zeros(0, np.int32), ids.astype(np.float16)][variant]
    if rng.random() < 0.3:
        del tensors[str(rng.choice(["answers", "answer_lengths"]))]
    return BINARY, frame(header, tensors)


def wrong_prefix(rng):
    header, tensors, _ = request_parts(rng, images=0)
    variant = int(rng.integers(4))
    if variant == 0:
        return BINARY, frame(header, tensors, magic=bytes(rng.integers(0, 256, 4, dtype=np.uint8)))
    if variant == 1:
        return BINARY, frame(header, tensors, version=int(rng.integers(0, 65536)))
    if variant == 2:
        return BINARY, frame(header, tensors, kind=int(rng.integers(0, 256)))
    return BINARY, bytes(rng.integers(0, 256, int(rng.integers(0, 64)), dtype=np.uint8))


def lying_tensors(rng):
    header, tensors, _ = request_parts(rng, images=0)
    head = json.dumps(header).encode()
    meta = {"answers": {"dtype": str(rng.choice(["I32", "U64", "F64", "BOGUS"])), "shape": [int(rng.choice([3, -1, 2**40]))],
                        "data_offsets": [0, int(rng.choice([12, 2**62, -4]))]}}
    st_head = json.dumps(meta).encode()
    size = int(rng.choice([len(st_head), 2**63, 0, len(st_head) + 100]))
    blob = struct.pack("<Q", size) + st_head + b"\x00" * int(rng.integers(0, 32))
    return BINARY, PREFIX.pack(b"SOPD", 1, 1, 0, len(head)) + head + blob


def wrong_header_types(rng):
    header, tensors, _ = request_parts(rng, images=0)
    field = str(rng.choice(["temperature", "top_k", "images", "messages", "logprobs_dtype", "request_id", "version", "return_full_logprobs"]))
    header[field] = [None, "NaN", 1e308, -(2**70), {"x": 1}, [[1]], "", True, float("nan"), "\udcff" * 3][int(rng.integers(10))]
    try:
        head = json.dumps(header).encode()
    except UnicodeEncodeError:
        head = json.dumps(header).encode("utf-8", "surrogatepass")
    return BINARY, frame(head, tensors)


def not_an_image(rng):
    header, tensors, blobs = request_parts(rng, images=1)
    variant = int(rng.integers(5))
    data = [bytes(rng.integers(0, 256, 200, dtype=np.uint8)), blobs[0][: len(blobs[0]) // 2], b"GIF89a" + b"\x00" * 30,
            b"\x89PNG\r\n\x1a\n" + b"\x00" * 50, b""][variant]
    tensors["image.0"] = np.frombuffer(data, dtype=np.uint8)
    if rng.random() < 0.5:  # the hash matches the bytes, so only the decoder can refuse them
        header["images"] = [sha(data)]
        header["messages"][0]["content"][0]["sha256"] = sha(data)
    return BINARY, frame(header, tensors)


def image_bomb(rng):
    header, tensors, _ = request_parts(rng, images=1)
    w, h = (int(x) for x in rng.choice([[100_000, 100_000], [2**31 - 1, 1], [1, 2**31 - 1], [65_535, 65_535], [0, 0], [50_000, 40_000]]))
    data = bomb_png(w, h) if rng.random() < 0.5 else real_bomb()
    tensors["image.0"] = np.frombuffer(data, dtype=np.uint8)
    header["images"] = [sha(data)]
    header["messages"][0]["content"][0]["sha256"] = sha(data)
    return BINARY, frame(header, tensors)


def json_hostile(rng):
    body = json.dumps(json_request(rng)).encode()
    variant = int(rng.integers(6))
    if variant == 0:
        return JSON, nested(rng, int(rng.choice([100, 1000, 100_000]))).encode()
    if variant == 1:  # a field nested deep
        return JSON, body[:-1] + f', "answers": {nested(rng, int(rng.choice([300, 5000])))}}}'.encode()
    if variant == 2:
        cut = bytearray(body)
        for pos in rng.integers(0, len(cut), int(rng.integers(1, 6))):
            cut[pos] = int(rng.integers(256))
        return JSON, bytes(cut)
    if variant == 3:
        return JSON, body[: int(rng.integers(0, len(body)))]
    req = json_request(rng)
    if variant == 4:
        req["answers"] = [[int(rng.choice([2**64, -(2**63) - 1, 2**100]))]]
        return JSON, json.dumps(req).encode()
    req["images"] = [{"sha256": "0" * 64, "data": base64.b64encode(bomb_png(100_000, 100_000)).decode()}]
    req["messages"][0]["content"] = [{"type": "image", "sha256": "0" * 64}, {"type": "text", "text": "x"}]
    return JSON, json.dumps(req).encode()


def valid(rng):
    return BINARY, valid_frame(rng)


KINDS: dict[str, Callable[[np.random.Generator], tuple[str, bytes]]] = {
    "valid": valid, "mutated": mutated, "truncated": truncated, "lying_header_length": lying_header_length,
    "nested_header": nested_header, "bad_answer_lengths": bad_answer_lengths, "bad_answer_tensor": bad_answer_tensor,
    "wrong_prefix": wrong_prefix, "lying_tensors": lying_tensors, "wrong_header_types": wrong_header_types,
    "not_an_image": not_an_image, "image_bomb": image_bomb, "json": json_hostile,
}


def hostile_inputs(n: int, seed: int = 0) -> list[Hostile]:
    """n inputs, the kinds in turn; input i comes from the generator seeded with (seed, i) alone."""
    names = list(KINDS)
    out = []
    for i in range(n):
        kind = names[i % len(names)]
        content_type, body = KINDS[kind](np.random.default_rng([seed, i]))
        out.append(Hostile(kind, i, content_type, body))
    return out


# ---- sending -------------------------------------------------------------------------------


def send_http(url: str, inputs: list[Hostile], workers: int = 4) -> list[tuple[Hostile, str]]:
    """(input, outcome): the HTTP status as text, or "dropped: <error>" when no reply came."""
    import httpx

    def one(client: httpx.Client, h: Hostile) -> tuple[Hostile, str]:
        try:
            r = client.post(url + "/v1/score", content=h.body, headers={"content-type": h.content_type})
            return h, str(r.status_code)
        except httpx.TransportError as e:
            return h, f"dropped: {type(e).__name__}"

    with httpx.Client(timeout=60) as client, ThreadPoolExecutor(workers) as pool:
        return list(pool.map(lambda h: one(client, h), inputs))


def send_zenoh(pool, prefix: str, inputs: list[Hostile], timeout: float = 30.0) -> list[tuple[Hostile, str]]:
    """Over zenoh (`protocol.zenoh_transport.ZenohPool`): the status of the reply's error code, 200, or "dropped"."""
    from protocol.errors import HTTP_STATUS, ErrorReply
    from protocol.zenoh_transport import NoReply

    out = []
    for h in inputs:
        try:
            r = pool.request(prefix, "score", h.body, h.content_type, timeout)
        except NoReply as e:
            out.append((h, f"dropped: {e}"))
            continue
        out.append((h, "200" if r.ok else str(HTTP_STATUS[ErrorReply.model_validate_json(r.content).error.code])))
    return out


def bad(results: list[tuple[Hostile, str]]) -> list[tuple[Hostile, str]]:
    """What must not happen: a 5xx, a dropped connection, or a 200 for a kind that is never valid."""
    never_valid = {"nested_header", "wrong_prefix", "lying_tensors", "image_bomb"}
    return [(h, s) for h, s in results if not s.isdigit() or s.startswith("5") or (s == "200" and h.kind in never_valid)]


def histogram(results: list[tuple[Hostile, str]]) -> dict[str, Counter]:
    out: dict[str, Counter] = {}
    for h, status in results:
        out.setdefault(h.kind, Counter())[status.split(":")[0]] += 1
    return out


def print_table(title: str, results: list[tuple[Hostile, str]]) -> None:
    hist = histogram(results)
    statuses = sorted({s for c in hist.values() for s in c})
    print(f"\n### {title}: {len(results)} inputs\n")
    print("| kind | " + " | ".join(statuses) + " |")
    print("| --- |" + " --- |" * len(statuses))
    for kind, c in hist.items():
        print(f"| {kind} | " + " | ".join(str(c.get(s, 0)) for s in statuses) + " |")
    total = Counter(s.split(":")[0] for _, s in results)
    print("| **all** | " + " | ".join(f"**{total.get(s, 0)}**" for s in statuses) + " |")


@contextlib.contextmanager
def zenoh_beside(srv):
    """`srv` (a `BackgroundServer`) served over zenoh too, on its own loop, through a router in this
    process -> (a `ZenohPool` connected to it, the replica's key prefix)."""
    from protocol.zenoh_transport import Router, ZenohPool, free_endpoint
    from teacher_server.zenoh_server import ZenohReplica

    endpoint = free_endpoint()
    found: list = []
    with Router([endpoint]):
        replica = ZenohReplica(srv.service, connect=[endpoint], replica_id="hostile")
        try:
            asyncio.run_coroutine_threadsafe(replica.run_when_ready(), srv.loop).result(30)
            pool = ZenohPool(endpoint, lambda _pool, announced, alive: alive and found.append(announced))
            try:
                deadline = time.monotonic() + 20
                while not found and time.monotonic() < deadline:
                    time.sleep(0.05)
                if not found:
                    raise TimeoutError("the replica did not announce itself over zenoh")
                yield pool, found[0].prefix
            finally:
                pool.close()
        finally:
            replica.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--n", type=int, default=3000, help="inputs over HTTP")
    p.add_argument("--zenoh", type=int, default=0, metavar="N", help="also send the first N over zenoh")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=4, help="concurrent HTTP clients")
    args = p.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from models.tiny import build_tiny
    from teacher_server.serve import BackgroundServer

    inputs = hostile_inputs(args.n, args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        model = build_tiny("teacher", Path(tmp) / "teacher", size="xs", seed=0)
        with BackgroundServer(server_config(model)) as srv:
            t0 = time.perf_counter()
            results = send_http(srv.url, inputs, args.workers)
            took = time.perf_counter() - t0
            print_table("HTTP", results)
            failures = bad(results)
            if args.zenoh:
                with zenoh_beside(srv) as (pool, prefix):
                    zresults = send_zenoh(pool, prefix, inputs[: args.zenoh])
                print_table("zenoh", zresults)
                failures += bad(zresults)
            still = send_http(srv.url, hostile_inputs(1, args.seed), 1)[0][1]  # input 0 is a valid frame
    for h, s in failures[:20]:
        print(f"  BAD #{h.index} {h.kind}: {s}")
    print(f"\nSUMMARY hostile inputs: {len(results)} over HTTP in {took:.0f}s{f', {args.zenoh} over zenoh' if args.zenoh else ''}; "
          f"{len(failures)} bad (5xx, dropped, or 200 for a kind never valid); a valid request afterwards: {still}")
    return 1 if failures or still != "200" else 0


def server_config(model):
    """The teacher the inputs are sent to: the tiny one, a 4 MiB body limit, 1M-pixel images."""
    from teacher_server.engine import EngineConfig
    from teacher_server.serve import ServeConfig

    return ServeConfig(EngineConfig(model=str(model), max_seq_len=256, max_image_pixels=1_000_000), port=0, max_body_bytes=4 << 20)


if __name__ == "__main__":
    raise SystemExit(main())
