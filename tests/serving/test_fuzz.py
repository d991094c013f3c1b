"""A seeded fuzzer: random structural mutations of valid frames, each checked against an independent oracle.

Every mutated frame must get the answer the oracle expects, over a connection that stays open: a valid frame an
action chunk, an invalid one a text reply "bad request: ...". Never an internal error, never a closed connection.
Mutations: keys dropped, added, duplicated under the other --repack name, renamed to non-strings; values swapped
for other types; images and states of other shapes, dtypes and values (empty, NaN, datetime, ...); prompts long,
empty and non-ASCII; seeds of every kind; hand-built array and scalar markers with broken shapes, dtypes, data and
out-of-range values; non-map frames; and byte flips / truncations of the encoded frame (either answer is fine,
but an answer it must be). Four clients fuzz at once, so bad frames meet good ones in the same batches.
"""

from __future__ import annotations

import math
import threading
from collections import Counter
from dataclasses import dataclass

import msgpack
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed

from acot.policy import CheckpointPolicy
from acot.serving.client import PolicyClient, ServerError
from acot.serving.server import ServeConfig
from acot.serving.wire import packb
from tests.serving.helpers import Running

MAX_PROMPT = 2000  # ServeConfig's default
STATE_DIM = 4
INVALID = object()  # the decoded value of a marker that must not decode


@dataclass
class Marker:
    """A hand-built msgpack array/scalar marker and what it must decode to (INVALID: it must be refused)."""

    raw: dict
    decoded: object


class Frames:
    """The fuzzed server's keys: camera 0 under the client name CAM0 (--repack), camera 1 and the state under the
    policy's own names."""

    CAM0 = "observation/image"

    def __init__(self, policy):
        self.cam0, self.cam1 = policy.spec["cameras"]["base_0_rgb"], policy.spec["cameras"]["wrist_0_rgb"]
        self.state = policy.spec["state_key"]
        self.required = [self.CAM0, self.cam1, self.state, "prompt"]
        self.known = {*self.required, self.cam0, "seed"}

    def valid(self, rng) -> dict:
        h, w = rng.integers(1, 40, size=2)
        return {
            self.CAM0: rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
            self.cam1: rng.integers(0, 256, (int(rng.integers(1, 40)), int(rng.integers(1, 40)), 3), dtype=np.uint8),
            self.state: rng.normal(size=STATE_DIM).astype(np.float32),
            "prompt": "reach goal 1",
        }


# ----------------------------------------------------------------------------------------- the independent oracle
def _is_image(x) -> bool:
    return isinstance(x, np.ndarray) and x.dtype == np.uint8 and x.ndim == 3 and x.shape[2] == 3 and x.size > 0


def _is_state(x) -> bool:
    if isinstance(x, list):
        return len(x) == STATE_DIM and all(type(v) in (int, float) and math.isfinite(v) for v in x)
    return (isinstance(x, np.ndarray) and x.dtype.kind in "iuf" and x.shape == (STATE_DIM,)
            and bool(np.isfinite(x.astype(np.float64)).all()))  # fmt: skip


def _is_seed(x) -> bool:
    return not isinstance(x, bool | np.bool_) and isinstance(x, int | np.integer) and 0 <= x < 2**63


def _contains_invalid(x) -> bool:
    if isinstance(x, Marker):
        return x.decoded is INVALID or _contains_invalid(x.decoded)
    if isinstance(x, dict):
        return any(_contains_invalid(k) or _contains_invalid(v) for k, v in x.items())
    if isinstance(x, list | tuple):
        return any(_contains_invalid(v) for v in x)
    return False


def _decoded(x):
    return x.decoded if isinstance(x, Marker) else x


def expect_valid(keys: Frames, frame) -> bool:
    if not isinstance(frame, dict) or _contains_invalid(frame):
        return False
    if not all(isinstance(k, str) or (isinstance(k, bytes) and _utf8(k)) for k in frame):
        return False
    f = {(k.decode() if isinstance(k, bytes) else k): _decoded(v) for k, v in frame.items()}
    if len(f) != len(frame):  # a str and a bytes key of one name
        return False
    if keys.CAM0 in f and keys.cam0 in f:  # both names of one field
        return False
    cam0 = f.get(keys.CAM0, f.get(keys.cam0))
    return (_is_image(cam0) and _is_image(f.get(keys.cam1)) and _is_state(f.get(keys.state))
            and isinstance(f.get("prompt"), str) and len(f["prompt"]) <= MAX_PROMPT
            and (f.get("seed") is None or _is_seed(f["seed"])))  # fmt: skip


def _utf8(b: bytes) -> bool:
    try:
        b.decode()
    except UnicodeDecodeError:
        return False
    return True


# ------------------------------------------------------------------------------------------------- the mutations
def pick(rng, options: list):
    """One of the options as it is (rng.choice would turn a mixed list into one numpy dtype)."""
    return options[int(rng.integers(len(options)))]


def random_value(rng, depth: int = 0):
    """Something of a random type: what a confused or hostile client might put anywhere."""
    kind = rng.integers(0, 14 if depth < 2 else 10)
    match kind:
        case 0:
            return None
        case 1:
            return bool(rng.integers(2))
        case 2:
            return pick(rng, [0, 1, -1, 7, 2**31, 2**63 - 1, -(2**63), 2**64 - 1])
        case 3:
            return pick(rng, [0.0, -2.5, 1e300, math.inf, -math.inf, math.nan])
        case 4:
            return "".join(rng.choice(list("ab é中\n\x00"), size=int(rng.integers(0, 12))))
        case 5:
            return rng.bytes(int(rng.integers(0, 12)))
        case 6:
            return random_array(rng)
        case 7:
            return pick(rng, [np.int8(-3), np.uint16(9), np.float16(0.5), np.float64(np.nan), np.bool_(True)])
        case 8:
            return random_marker(rng)
        case 9:
            return [float(v) for v in rng.normal(size=int(rng.integers(0, 6)))]
        case 10 | 11:
            return [random_value(rng, depth + 1) for _ in range(int(rng.integers(0, 4)))]
        case _:
            return {str(rng.integers(100)): random_value(rng, depth + 1) for _ in range(int(rng.integers(0, 3)))}


def random_array(rng) -> np.ndarray:
    dtype = rng.choice(["uint8", "int8", "int16", "int64", "uint64", "float16", "float32", "float64", "bool",
                        "datetime64[s]", "timedelta64[ms]", "<U3", "|S2"])  # fmt: skip
    ndim = int(rng.integers(0, 4))
    shape = tuple(int(s) for s in rng.choice([0, 1, 2, 3, 4, 5], size=ndim))
    if ndim == 3 and rng.integers(2):
        shape = (*shape[:2], 3)
    if dtype.startswith(("<U", "|S")):
        return np.full(shape, "ab", dtype=dtype)
    x = rng.integers(0, 100, size=shape)
    if dtype.startswith(("float", "datetime", "timedelta")) or rng.integers(3) == 0:
        x = rng.choice([0.0, 1.5, np.nan, np.inf], size=shape) if dtype.startswith("float") else x
    return np.asarray(x).astype(dtype)


def random_marker(rng) -> Marker:
    """A hand-built array or scalar marker: sometimes well formed (and what it decodes to), mostly broken."""
    if rng.integers(2):
        value, dtype = [(1000, "|i1"), (-1, "<u2"), (2**64 - 1, "<i8"), (1e10, "<f2"), ("x", "<i4"), (None, "<f4"),
                        ([1], "<f4"), (3, "|O"), (3, "<c8"), (3, None), (3, 5), (3, "nonsense"), (3, "i4,f4"),
                        (5, "<f4"), (-7, "<i2"), (True, "|b1")][int(rng.integers(16))]  # fmt: skip
        raw = {b"__npgeneric__": True, b"data": value, b"dtype": dtype}
        ok = {(5, "<f4"): np.float32(5), (-7, "<i2"): np.int16(-7), (True, "|b1"): np.bool_(True)}
        hashable = isinstance(value, int | float | str | None) and isinstance(dtype, str)
        return Marker(raw, ok.get((value, dtype), INVALID) if hashable else INVALID)
    good = rng.integers(0, 256, (2, 2), dtype=np.uint8)
    raw = {b"__ndarray__": True, b"data": good.tobytes(), b"dtype": "|u1", b"shape": [2, 2]}
    choice = int(rng.integers(10))
    broken = [(b"shape", [math.inf]), (b"shape", [2, -2]), (b"shape", [2.0, 2.0]), (b"shape", ["2", 2]),
              (b"shape", None), (b"shape", [2**40, 2**40]), (b"dtype", "|O"), (b"dtype", None), (b"data", "str"),
              (b"data", b"\x00" * 3)]  # fmt: skip
    if choice < len(broken) and rng.integers(4):
        field, bad = broken[choice]
        return Marker({**raw, field: bad}, INVALID)
    if rng.integers(2):
        raw.pop(rng.choice([b"shape", b"dtype", b"data"]))
        return Marker(raw, INVALID)
    return Marker(raw, good)


def mutate(rng, keys: Frames, frame: dict) -> tuple[object, str]:
    """One random structural mutation of a frame -> (the new frame, what was done)."""
    f = dict(frame)
    key = str(rng.choice(keys.required))
    match int(rng.integers(14)):
        case 0:
            f.pop(key, None)
            return f, f"drop {key}"
        case 1:
            name = "".join(rng.choice(list("xyz/._"), size=int(rng.integers(1, 8))))
            if name in keys.known:
                return f, "nothing"
            f[name] = random_value(rng)
            return f, f"add {name!r}"
        case 2:
            f[key] = random_value(rng)
            return f, f"{key} -> {type(_decoded(f[key])).__name__}"
        case 3:
            h, w = (int(v) for v in rng.choice([0, 1, 2, 17, 64], size=2))
            c = int(rng.choice([3, 3, 1, 4]))
            f[rng.choice([keys.CAM0, keys.cam1])] = np.zeros((h, w, c), dtype=rng.choice(["uint8", "uint8", "int16"]))
            return f, f"image {h}x{w}x{c}"
        case 4:
            n = int(rng.choice([0, 1, 3, 4, 4, 5, 8]))
            dtype = str(rng.choice(["float32", "float64", "int32", "uint8", "float16", "bool", "datetime64[s]"]))
            state = np.abs(rng.normal(size=n)).astype(dtype) if dtype != "datetime64[s]" else np.zeros(n, dtype)
            f[keys.state] = state
            return f, f"state {dtype} ({n},)"
        case 5:
            old = f.get(keys.state)
            state = np.array(old, dtype=np.float32) if _is_state(old) else np.zeros(STATE_DIM, np.float32)
            if state.size:
                state[int(rng.integers(state.size))] = rng.choice([np.nan, np.inf, -np.inf, 1e30])
            f[keys.state] = state
            return f, "state with a non-finite or huge value"
        case 6:
            n = int(rng.choice([0, 1, 80, MAX_PROMPT, MAX_PROMPT + 1, 5 * MAX_PROMPT]))
            f["prompt"] = "".join(rng.choice(list("pick é 中\t"), size=n))
            return f, f"prompt of {n} characters"
        case 7:
            f["seed"] = pick(rng, [0, 5, 2**63 - 1, 2**63, -1, 1.5, True, "3", None, np.int64(4), np.uint64(2**63)])
            return f, f"seed {f['seed']!r}"
        case 8:
            f[keys.cam0] = f.get(keys.CAM0, np.zeros((2, 2, 3), np.uint8))  # the same field under its other name
            if rng.integers(2):
                f.pop(keys.CAM0, None)
            return f, "camera 0 under the policy's name"
        case 9:
            f[key] = random_marker(rng)
            return f, f"{key} -> marker"
        case 10:
            k = pick(rng, list(f)) if f else key
            f[k.encode() if isinstance(k, str) and rng.integers(2) else int(rng.integers(9))] = f.pop(k)
            return f, f"key {k!r} renamed to bytes or int"
        case 11:
            return random_value(rng), "not a map"
        case 12:
            return [f], "frame inside a list"
        case _:
            f[key] = {"nested": f.get(key)}
            return f, f"{key} nested in a map"


def encode(x):
    """Pack a (mutated) frame, markers as their raw maps."""
    if isinstance(x, Marker):
        return x.raw
    if isinstance(x, dict):
        return {k: encode(v) for k, v in x.items()}
    if isinstance(x, list):
        return [encode(v) for v in x]
    return x


def corrupt(rng, data: bytes) -> bytes:
    b = bytearray(data)
    for _ in range(int(rng.integers(1, 4))):
        i = int(rng.integers(len(b)))
        match int(rng.integers(3)):
            case 0:
                b[i] = int(rng.integers(256))
            case 1:
                del b[i:]
            case _:
                b[i:i] = rng.bytes(int(rng.integers(1, 6)))
        if not b:
            b = bytearray(b"\xc1")
    return bytes(b)


def fuzz(policy, port: int, seed: int, count: int, tally: Counter) -> list[str]:
    """Send `count` mutated frames over one connection; -> every mismatch with the oracle, described. tally counts
    the answers the oracle expected."""
    rng, keys, failures = np.random.default_rng(seed), Frames(policy), []
    client = PolicyClient("127.0.0.1", port, timeout=60)
    for i in range(count):
        frame, done = keys.valid(rng), []
        for _ in range(pick(rng, [0, 1, 1, 1, 1, 2, 3])):
            frame, what = mutate(rng, keys, frame) if isinstance(frame, dict) else (frame, "")
            done.append(what)
        try:
            data = packb(encode(frame))
        except (TypeError, ValueError, OverflowError, msgpack.exceptions.PackException) as exc:
            failures.append(f"#{i} {done}: the test's own encoder refused it ({exc!r})")
            continue
        expected = "valid" if expect_valid(keys, frame) else "bad"
        if rng.integers(8) == 0:
            data, expected = corrupt(rng, data), "any"
            done.append("bytes corrupted")
        try:
            reply = client.send_raw(data)
            got = "valid" if np.asarray(reply["actions"]).shape == (10, 4) else f"reply {sorted(reply)}"
        except ServerError as exc:
            got = "bad" if str(exc).startswith("bad request: ") else f"error {exc}"
        except ConnectionClosed as exc:
            got = f"connection closed ({exc})"
            client.close()
            client = PolicyClient("127.0.0.1", port, timeout=60)
        tally[expected] += 1
        if got != expected and not (expected == "any" and got in ("valid", "bad")):
            failures.append(f"#{i} {done}: expected {expected}, got {got}")
    client.close()
    return failures


def run_fuzzers(checkpoint, seeds: range, count: int) -> None:
    policy = CheckpointPolicy(checkpoint)
    cfg = ServeConfig(host="127.0.0.1", port=0, repack={Frames.CAM0: policy.spec["cameras"]["base_0_rgb"]})
    failures: list[str] = []
    tally: Counter = Counter()
    with Running(policy, cfg) as running:
        threads = [threading.Thread(target=lambda s=s: failures.extend(fuzz(policy, running.port, s, count, tally)))
                   for s in seeds]  # fmt: skip
        for t in threads:
            t.start()
        for t in threads:
            t.join(600)
    assert not failures, f"{len(failures)} of {len(seeds) * count} fuzzed frames went wrong:\n" + "\n".join(
        failures[:25]
    )
    total = len(seeds) * count  # the corpus exercises both answers, not mostly one
    assert tally["valid"] > 0.15 * total and tally["bad"] > 0.4 * total, tally


def test_fuzzed_frames_get_the_answer_the_oracle_expects(checkpoint):
    run_fuzzers(checkpoint, range(4), 75)


@pytest.mark.slow
def test_fuzzed_frames_many_seeds(checkpoint):
    run_fuzzers(checkpoint, range(100, 104), 1500)
