"""Convert an official ACoT-VLA (JAX / orbax) checkpoint into the flat safetensors file that `acot` loads.

Side venv: the same one as scripts/official_acot_golden.py (created on first use under
~/.cache/acot/official-acot-venv, override with --venv or $ACOT_OFFICIAL_VENV: CPU jax 0.5.3, flax 0.10.2,
orbax-checkpoint 0.11.13, ... by package name), with the official modules extracted from --official (a bare git dir
or a checkout). Inside it, the checkpoint is read with the official `openpi.models.model.restore_params` (the
params item of an orbax checkpoint, with nnx's trailing "value" removed) and written as one safetensors file whose
names are the param tree's paths joined by "/" (e.g. `PaliGemma/llm/layers/attn/q_einsum_1/w`; scanned layers stay
stacked). `acot` recognises that layout (`official_acot`) and unstacks / reshapes it on load:

    .venv/bin/python scripts/convert_official_acot.py CHECKPOINT/30000/params acot_official.safetensors
    acot load-report acot acot_official.safetensors --size paper
    acot train ... --init-from acot_official.safetensors        (or: acot import ...)

CHECKPOINT may be the step folder (with params/ inside) or its params/ folder. Tensors keep their stored dtype
(float32 or bfloat16) unless --float32. Tested on a tiny orbax checkpoint that
`scripts/official_acot_golden.py --check-convert` writes; no real official checkpoint is available here.
"""

from __future__ import annotations

import argparse
import json
import struct
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import official_acot_golden as golden  # noqa: E402  (the side venv and the extraction of the official modules)


def outer(args: argparse.Namespace) -> None:
    venv = Path(args.venv).expanduser()
    python = golden.ensure_venv(venv)
    official_src, _ = golden.extract_official(Path(args.official), venv.parent)
    cmd = [str(python), __file__, "--inner", str(Path(args.checkpoint).resolve()), str(Path(args.out).resolve())]
    subprocess.run(cmd + (["--float32"] if args.float32 else []), check=True, env=golden.side_env(official_src))


def write_safetensors(tensors: dict, path: Path) -> None:
    """A safetensors file written tensor by tensor (no second copy of a multi-GB tree in memory); bfloat16
    arrays (ml_dtypes) are stored as BF16, which safetensors' numpy writer does not know."""
    import numpy as np

    codes = {"float32": "F32", "float16": "F16", "bfloat16": "BF16", "float64": "F64", "int32": "I32",
             "int64": "I64", "bool": "BOOL", "uint8": "U8"}  # fmt: skip
    header, offset = {"__metadata__": {"format": "official ACoT-VLA params, '/'-joined flax paths"}}, 0
    for name in sorted(tensors):
        array = tensors[name]
        if str(array.dtype) not in codes:
            raise SystemExit(f"{name}: dtype {array.dtype} has no safetensors code here")
        size = array.size * array.dtype.itemsize
        header[name] = {"dtype": codes[str(array.dtype)], "shape": list(array.shape), "data_offsets": [offset,
                        offset + size]}  # fmt: skip
        offset += size
    blob = json.dumps(header, separators=(",", ":")).encode()
    blob += b" " * (-len(blob) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(blob)) + blob)
        for name in sorted(tensors):
            f.write(np.ascontiguousarray(tensors[name]).tobytes())


def inner(args: argparse.Namespace) -> None:
    import jax
    import numpy as np
    from openpi.models.model import restore_params

    path = Path(args.checkpoint)
    if (path / "params").is_dir():
        path = path / "params"
    params = restore_params(path, restore_type=np.ndarray)
    flat = {}
    for key_path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]:
        name = "/".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in key_path)
        array = np.asarray(leaf)
        flat[name] = array.astype(np.float32) if args.float32 and array.dtype.kind == "f" else array
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_safetensors(flat, out)
    total = sum(a.size for a in flat.values())
    print(f"wrote {out}: {len(flat)} tensors, {total / 1e6:.1f}M values")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="orbax checkpoint: a step folder with params/, or the params/ folder")
    parser.add_argument("out", help="the safetensors file to write")
    parser.add_argument("--float32", action="store_true", help="store every float tensor as float32")
    parser.add_argument("--official", default=golden.DEFAULT_OFFICIAL, help="official ACoT-VLA checkout or git dir")
    parser.add_argument("--venv", default=str(golden.DEFAULT_VENV), help="side venv (created if missing)")
    parser.add_argument("--inner", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    (inner if args.inner else outer)(args)


if __name__ == "__main__":
    sys.exit(main())
