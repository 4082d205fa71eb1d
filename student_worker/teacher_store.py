"""The teacher's replies stored with its answers: score a fixed answer once, train on it every epoch.

What a teacher says about a fixed answer never changes (scoring is a pure function of the
request), so the reply to a reference answer (the teacher's own, or a human label) can be kept and
read back instead of asked for again. `sopd teacher label --store-distributions` and `sopd teacher
score-store` write a store; `sopd student train --teacher-store DIR` reads it, and asks the live
teacher only for what it does not hold (the student's own samples).

Layout of a store folder (beside the labels' JSONL, `teacher.jsonl` -> `teacher.store/`):

    manifest.json          {"format", "version", "header", "shard_entries", "shards": [{"file",
                            "entries", "positions", "bytes", "sha256"}, ...]}
    shard-00000.safetensors
    shard-00001.safetensors ...

`header` names what every entry depends on besides its prompt and answer: the teacher (model,
revision, architecture, dtype, vocabulary size), its tokenizer fingerprint, the temperature, k and
the log-probs' dtype. A shard is a safetensors file (raw little-endian arrays; never pickle) of
`shard_entries` entries, the last one fewer, with the header in its metadata (key `sopd-teacher-store`):

    keys            U8  [E, 32]  each entry's key (`entry_key`)
    lengths         I32 [E]      answer tokens per entry
    answers         I32 [N]      the answers' ids, concatenated (checked against the answer asked)
    topk_ids        I32 [N, k]   the reply's fields, as on the wire (docs/WIRE.md)
    topk_logprobs   F16 [N, k]   (F32 when the header's dtype is float32)
    tail_logprob, entropy, sampled_logprob  F32 [N]

An entry's key is the SHA-256 of the header and the request it stands for: the messages as the
trainer sends them (images by the sha256 of their bytes; the teacher renders them with its own
processor, so the teacher's identity and the messages fix its rendered prompt) and the answer's ids.

Integrity: the manifest holds every shard's size and SHA-256, checked when a store is opened; a
truncated or corrupted shard, or one written under another header, is refused (`StoreError`,
naming the file), so an entry that cannot be read is never used. Writing is resumable and
deterministic: entries go into shards in the order they are added, a full shard is written to a
temporary file, synced and renamed, then the manifest; a job killed halfway loses only the shard it
was filling, and rerun on the same input adds the same entries to the same shards, so it ends with
the same store as one uninterrupted run. Only `close` writes the last, partial shard.

numpy and safetensors only (no torch): the labeller imports it without the trainer's weight.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from safetensors import SafetensorError
from safetensors.numpy import load as st_load
from safetensors.numpy import save as st_save

from protocol.schema import ScoreReply, TeacherInfo

FORMAT = "sopd-teacher-store"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
SHARD_ENTRIES = 256  # entries a shard: ~25k answer positions at the demo's answer lengths, ~3 MB at k 20
# What a reader keeps in memory: an epoch draws its answers in a shuffled order, so every shard is
# read again and again; within this budget (the demo's 3,000 answers are ~40 MB) each is read once.
CACHE_BYTES = 1 << 30
_TENSORS = ("keys", "lengths", "answers", "topk_ids", "topk_logprobs", "tail_logprob", "entropy", "sampled_logprob")


class StoreError(ValueError):
    """A store that must not be used: another teacher, tokenizer, temperature or k, or a damaged
    shard. The message names what differs (or the file) and what to do."""


def default_path(labels: Path) -> Path:
    """Where a labels file's store lives by default: `teacher.jsonl` -> `teacher.store/`."""
    labels = Path(labels)
    return labels.with_name(labels.name.removesuffix(".jsonl") + ".store")


@dataclass(frozen=True)
class StoreHeader:
    """What every entry of a store depends on besides its prompt and answer."""

    model: str
    revision: str | None
    model_type: str
    dtype: str
    vocab_size: int
    is_vision: bool
    tokenizer: str  # the teacher tokenizer's fingerprint (sha256, docs/WIRE.md)
    temperature: float
    top_k: int
    logprobs_dtype: str = "float16"

    @classmethod
    def of(cls, info: TeacherInfo, *, temperature: float, top_k: int, logprobs_dtype: str = "float16") -> StoreHeader:
        if top_k < 1:
            raise StoreError(f"top_k {top_k}: a store holds top-k replies (k >= 1)")
        return cls(model=info.model, revision=info.revision, model_type=info.model_type, dtype=info.dtype,
                   vocab_size=info.vocab_size, is_vision=info.is_vision, tokenizer=info.tokenizer.sha256,
                   temperature=float(temperature), top_k=int(top_k), logprobs_dtype=logprobs_dtype)

    @classmethod
    def from_json(cls, data: dict) -> StoreHeader:
        try:
            return cls(**data)
        except TypeError as e:
            raise StoreError(f"store header is malformed: {e}") from None

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    def teacher_mismatch(self, info: TeacherInfo) -> list[str]:
        """What differs between the teacher that wrote this store and `info`'s: one phrase per
        difference, naming it ('teacher model', 'tokenizer', ...) with both values."""
        pairs = [("teacher model", self.model, info.model), ("teacher revision", self.revision, info.revision),
                 ("teacher architecture", self.model_type, info.model_type), ("teacher dtype", self.dtype, info.dtype),
                 ("teacher vocabulary size", self.vocab_size, info.vocab_size),
                 ("tokenizer", self.tokenizer[:16], info.tokenizer.sha256[:16])]
        return [f"{name}: the store's {a!r}, the teacher's {b!r}" for name, a, b in pairs if a != b]

    def scoring_mismatch(self, *, temperature: float, top_k: int, logprobs_dtype: str) -> list[str]:
        """What differs between the scoring this store holds and the one a run asks for."""
        pairs = [("temperature", self.temperature, float(temperature)), ("top_k", self.top_k, int(top_k)),
                 ("logprobs dtype", self.logprobs_dtype, logprobs_dtype)]
        return [f"{name}: the store's {a!r}, this run's {b!r}" for name, a, b in pairs if a != b]


def _canonical(obj) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False).encode()


def messages_json(messages: Sequence) -> list:
    """Protocol messages (pydantic `Message`s or their dicts) as plain JSON, for a key."""
    return [m.model_dump(mode="json") if hasattr(m, "model_dump") else m for m in messages]


def prompt_digest(header: StoreHeader, messages: Sequence) -> bytes:
    """The part of every key one prompt's answers share: computed once a prompt (`entry_key`)."""
    return hashlib.sha256(_canonical({"format": FORMAT, "header": header.to_json(), "messages": messages_json(messages)})).digest()


def entry_key(prompt: bytes, answer: Sequence[int]) -> bytes:
    """The 32-byte key of one entry: the prompt's digest (`prompt_digest`) and the answer's ids."""
    return hashlib.sha256(prompt + np.asarray(answer, dtype="<i4").tobytes()).digest()


@dataclass
class Entry:
    """One stored answer: its ids and the teacher's reply rows for it ([L] or [L, k])."""

    answer: np.ndarray
    topk_ids: np.ndarray
    topk_logprobs: np.ndarray
    tail_logprob: np.ndarray
    entropy: np.ndarray
    sampled_logprob: np.ndarray


def _file_digest(path: Path) -> tuple[int, str]:
    h, size = hashlib.sha256(), 0
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
            size += len(chunk)
    return size, h.hexdigest()


def _write_atomic(path: Path, data: bytes) -> None:
    """Write, sync, rename, sync the folder: after a crash the file is either whole or absent."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _read_manifest(root: Path) -> dict:
    path = root / MANIFEST
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise StoreError(f"{root}: not a teacher store (no {MANIFEST}); write one with `sopd teacher score-store` "
                         "or `sopd teacher label --store-distributions`") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise StoreError(f"{path}: not valid JSON ({e}); the store is damaged: write it again") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise StoreError(f"{path}: not a {FORMAT} manifest")
    if manifest.get("version") != FORMAT_VERSION:
        raise StoreError(f"{path}: store format version {manifest.get('version')}; this sopd reads {FORMAT_VERSION}")
    if not isinstance(manifest.get("shards"), list) or not isinstance(manifest.get("header"), dict):
        raise StoreError(f"{path}: the manifest lacks its header or its list of shards")
    return manifest


def _load_shard(root: Path, spec: dict, header: StoreHeader) -> dict[str, np.ndarray]:
    """A shard's tensors, after its size, checksum, header and shapes are checked (StoreError if not)."""
    try:
        path, want_bytes, want_sha = root / spec["file"], int(spec["bytes"]), spec["sha256"]
        entries, positions = int(spec["entries"]), int(spec["positions"])
    except (KeyError, TypeError, ValueError):
        raise StoreError(f"{root / MANIFEST}: a shard's record is malformed: {spec!r}") from None
    if not path.is_file():
        raise StoreError(f"{path}: missing (the manifest lists it); write the store again")
    data = path.read_bytes()
    if len(data) != want_bytes:
        raise StoreError(f"{path}: {len(data)} bytes, the manifest says {want_bytes}: the shard is truncated or "
                         "was overwritten; rerun the command that wrote the store (it rewrites damaged shards)")
    if hashlib.sha256(data).hexdigest() != want_sha:
        raise StoreError(f"{path}: its SHA-256 does not match the manifest's: the shard is corrupted; rerun the "
                         "command that wrote the store (it rewrites damaged shards)")
    try:
        tensors = st_load(data)
    except (SafetensorError, ValueError, OverflowError) as e:
        raise StoreError(f"{path}: not a readable safetensors file ({e})") from None
    # The header travels in each shard too: a shard copied in from another store is refused.
    meta = _metadata(data)
    if meta.get(FORMAT) != json.dumps(header.to_json(), sort_keys=True):
        raise StoreError(f"{path}: written under another header than its manifest's (a shard of another store?)")
    _check_shapes(path, tensors, entries, positions, header)
    return tensors


def _metadata(data: bytes) -> dict:
    """The `__metadata__` of a safetensors blob (its JSON header), without loading tensors."""
    n = int.from_bytes(data[:8], "little")
    head = json.loads(data[8 : 8 + n])
    return head.get("__metadata__", {}) or {}


def _check_shapes(path: Path, t: dict[str, np.ndarray], entries: int, positions: int, header: StoreHeader) -> None:
    missing = [name for name in _TENSORS if name not in t]
    if missing:
        raise StoreError(f"{path}: lacks tensors {missing}")
    k, lp = header.top_k, np.float16 if header.logprobs_dtype == "float16" else np.float32
    want = {"keys": ((entries, 32), np.uint8), "lengths": ((entries,), np.int32), "answers": ((positions,), np.int32),
            "topk_ids": ((positions, k), np.int32), "topk_logprobs": ((positions, k), lp),
            "tail_logprob": ((positions,), np.float32), "entropy": ((positions,), np.float32),
            "sampled_logprob": ((positions,), np.float32)}
    for name, (shape, dtype) in want.items():
        if t[name].shape != shape or t[name].dtype != dtype:
            raise StoreError(f"{path}: tensor {name} is {t[name].dtype} {t[name].shape}, expected {np.dtype(dtype)} {shape}")
    if t["lengths"].min() < 1 or int(t["lengths"].astype(np.int64).sum()) != positions:
        raise StoreError(f"{path}: its answer lengths do not add up to its {positions} positions")


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------


class TeacherStore:
    """A store opened for reading: every shard checked (`StoreError` on the first bad one), the keys
    indexed; the rows read back on demand, the shards last read kept in memory up to `cache_bytes`
    (a shard dropped from it is read and checked again when next needed)."""

    def __init__(self, root: str | Path, *, cache_bytes: int = CACHE_BYTES):
        self.root, self.cache_bytes = Path(root), cache_bytes
        manifest = _read_manifest(self.root)
        self.header = StoreHeader.from_json(manifest["header"])
        self.shards = manifest["shards"]
        self.index: dict[bytes, tuple[int, int]] = {}  # key -> (shard, entry)
        self._offsets: list[np.ndarray] = []
        self._cache: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()
        for s, spec in enumerate(self.shards):
            tensors = _load_shard(self.root, spec, self.header)  # checks every shard once, up front
            self._offsets.append(np.concatenate([[0], np.cumsum(tensors["lengths"].astype(np.int64))]))
            for e, key in enumerate(tensors["keys"]):
                self.index.setdefault(key.tobytes(), (s, e))
            self._remember(s, tensors)
        self.positions = sum(int(spec["positions"]) for spec in self.shards)
        self.bytes = sum(int(spec["bytes"]) for spec in self.shards)

    def __len__(self) -> int:
        return len(self.index)

    def __contains__(self, key: bytes) -> bool:
        return key in self.index

    def _remember(self, s: int, tensors: dict[str, np.ndarray]) -> None:
        self._cache[s] = tensors
        self._cache.move_to_end(s)
        while len(self._cache) > 1 and sum(int(self.shards[i]["bytes"]) for i in self._cache) > self.cache_bytes:
            self._cache.popitem(last=False)

    def _shard(self, s: int) -> dict[str, np.ndarray]:
        if s in self._cache:
            self._cache.move_to_end(s)
            return self._cache[s]
        tensors = _load_shard(self.root, self.shards[s], self.header)  # checked again: the file may have changed
        self._remember(s, tensors)
        return tensors

    def get(self, key: bytes, answer: Sequence[int] | None = None) -> Entry | None:
        """The entry under `key`, or None. With `answer`, an entry whose stored ids differ is not
        returned (a guard on the key, never expected to trip)."""
        where = self.index.get(key)
        if where is None:
            return None
        s, e = where
        t, offsets = self._shard(s), self._offsets[s]
        rows = slice(int(offsets[e]), int(offsets[e + 1]))
        ids = t["answers"][rows]
        if answer is not None and (len(answer) != len(ids) or not np.array_equal(ids, np.asarray(answer, dtype=np.int32))):
            return None
        return Entry(ids, t["topk_ids"][rows], t["topk_logprobs"][rows], t["tail_logprob"][rows], t["entropy"][rows],
                     t["sampled_logprob"][rows])

    def reply(self, messages: Sequence, answers: Sequence[Sequence[int]]) -> ScoreReply | None:
        """The teacher's reply to one prompt's answers, as the live teacher would send it, when every
        answer is stored; else None (the live teacher scores the prompt)."""
        prompt = prompt_digest(self.header, messages)
        entries = [self.get(entry_key(prompt, a), a) for a in answers]
        if any(e is None for e in entries):
            return None
        cat = lambda name: np.concatenate([getattr(e, name) for e in entries])  # noqa: E731
        return ScoreReply(request_id="stored", model=self.header.model, temperature=self.header.temperature,
                          top_k=self.header.top_k, lengths=[len(a) for a in answers], topk_ids=cat("topk_ids"),
                          topk_logprobs=cat("topk_logprobs"), tail_logprob=cat("tail_logprob"), entropy=cat("entropy"),
                          sampled_logprob=cat("sampled_logprob"))

    def check(self, *, info: TeacherInfo | None, temperature: float, top_k: int, logprobs_dtype: str) -> None:
        """StoreError naming every difference between this store and the run that would read it:
        the teacher it attached (when there is one), the temperature, k and dtype it trains with."""
        problems = self.header.scoring_mismatch(temperature=temperature, top_k=top_k, logprobs_dtype=logprobs_dtype)
        if info is not None:
            problems = self.header.teacher_mismatch(info) + problems
        if problems:
            raise StoreError(f"the teacher store {self.root} does not match this run: " + "; ".join(problems)
                             + ". Write a store for this teacher and setting (sopd teacher score-store), or leave "
                               "--teacher-store out")


# ---------------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------------


class StoreWriter:
    """Adds entries to a store, resumably (the module docstring says how).

    Opening an existing store keeps its shards that pass their checks, in order; the first one
    that does not is dropped with every shard after it (`dropped` names them), so they are
    written again, in the same order, by the rerun. A store written under another header is
    refused (`StoreError`): one store, one teacher and setting."""

    def __init__(self, root: str | Path, header: StoreHeader, *, shard_entries: int = SHARD_ENTRIES):
        if shard_entries < 1:
            raise StoreError(f"shard_entries {shard_entries}: must be >= 1")
        self.root, self.header = Path(root), header
        self.dropped: list[str] = []  # shards found damaged (the first) and those after it, written again
        self.damage: str | None = None  # what was wrong with the first dropped shard
        self.known: set[bytes] = set()
        self._pending: list[tuple[bytes, Entry]] = []
        self._pending_keys: set[bytes] = set()
        if (self.root / MANIFEST).is_file():
            manifest = _read_manifest(self.root)
            theirs = StoreHeader.from_json(manifest["header"])
            if theirs != header:
                diffs = [f"{f}: the store's {getattr(theirs, f)!r}, this job's {getattr(header, f)!r}"
                         for f in (fl.name for fl in dataclasses.fields(StoreHeader)) if getattr(theirs, f) != getattr(header, f)]
                raise StoreError(f"{self.root} holds another teacher's or setting's replies ({'; '.join(diffs)}); "
                                 "give another store folder, or delete this one")
            self.shard_entries = int(manifest.get("shard_entries", shard_entries))
            self.shards = []
            for spec in manifest["shards"]:
                try:
                    tensors = _load_shard(self.root, spec, header)
                except StoreError as e:
                    self.dropped = [s["file"] for s in manifest["shards"][len(self.shards):]]
                    self.damage = str(e)
                    break
                self.known.update(k.tobytes() for k in tensors["keys"])
                self.shards.append(spec)
        else:
            self.root.mkdir(parents=True, exist_ok=True)
            self.shard_entries, self.shards = shard_entries, []
        listed = {s["file"] for s in self.shards}
        for stray in self.root.glob("shard-*"):  # a killed job's temporary file, or a dropped shard
            if stray.name not in listed:
                stray.unlink()
        self._write_manifest()

    def __contains__(self, key: bytes) -> bool:
        return key in self.known or key in self._pending_keys

    def add(self, key: bytes, answer: Sequence[int], reply: ScoreReply, index: int = 0) -> bool:
        """Add answer `index` of `reply` (the teacher's reply to it) under `key`; False when the
        store already holds that key (the entry is the same: scoring is a pure function)."""
        if key in self:
            return False
        if reply.temperature != self.header.temperature or reply.top_k != self.header.top_k:
            raise StoreError(f"a reply at temperature {reply.temperature}, top_k {reply.top_k} does not belong in a store "
                             f"of {self.header.temperature}, {self.header.top_k}")
        rows = reply.answer(index)
        if len(answer) != len(rows.entropy):
            raise StoreError(f"the reply has {len(rows.entropy)} positions for an answer of {len(answer)} tokens")
        lp = np.float16 if self.header.logprobs_dtype == "float16" else np.float32
        if rows.topk_logprobs.dtype != lp:
            raise StoreError(f"the reply's log-probs are {rows.topk_logprobs.dtype}; this store holds {np.dtype(lp)}")
        entry = Entry(np.asarray(answer, dtype=np.int32), rows.topk_ids.astype(np.int32), rows.topk_logprobs,
                      rows.tail_logprob.astype(np.float32), rows.entropy.astype(np.float32),
                      rows.sampled_logprob.astype(np.float32))
        self._pending.append((key, entry))
        self._pending_keys.add(key)
        if len(self._pending) >= self.shard_entries:
            self._commit()
        return True

    def close(self) -> None:
        """Write the last, partial shard: only a job that went through its whole input calls this."""
        if self._pending:
            self._commit()

    def _commit(self) -> None:
        keys, entries = zip(*self._pending)
        tensors = {"keys": np.frombuffer(b"".join(keys), dtype=np.uint8).reshape(len(keys), 32),
                   "lengths": np.asarray([len(e.answer) for e in entries], dtype=np.int32)}
        for name in _TENSORS[2:]:
            tensors[name] = np.ascontiguousarray(np.concatenate([getattr(e, "answer" if name == "answers" else name) for e in entries]))
        # One metadata key: safetensors writes a map's keys in no fixed order, and a shard's bytes must not vary
        blob = st_save(tensors, metadata={FORMAT: json.dumps(self.header.to_json(), sort_keys=True)})
        name = f"shard-{len(self.shards):05d}.safetensors"
        _write_atomic(self.root / name, blob)
        self.shards.append({"file": name, "entries": len(entries), "positions": int(tensors["lengths"].astype(np.int64).sum()),
                            "bytes": len(blob), "sha256": hashlib.sha256(blob).hexdigest()})
        self._write_manifest()  # after the shard: a manifest never lists a shard that is not whole
        self.known.update(keys)
        self._pending, self._pending_keys = [], set()

    def _write_manifest(self) -> None:
        manifest = {"format": FORMAT, "version": FORMAT_VERSION, "header": self.header.to_json(),
                    "shard_entries": self.shard_entries, "shards": self.shards}
        _write_atomic(self.root / MANIFEST, (json.dumps(manifest, indent=1) + "\n").encode())
