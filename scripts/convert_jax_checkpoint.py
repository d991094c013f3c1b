"""Convert an openpi-style JAX / orbax checkpoint (openpi's pi0 / pi0.5, or the official ACoT-VLA) into the flat
safetensors file that `acot` loads.

Side venv: the same one as scripts/official_acot_golden.py (created on first use under
~/.cache/acot/official-acot-venv, override with --venv or $ACOT_OFFICIAL_VENV: CPU jax 0.5.3, flax 0.10.2,
orbax-checkpoint 0.11.13, ... by package name), with the model modules extracted from --official (a bare git dir or
a checkout of the official ACoT-VLA, whose `restore_params` is openpi's). Inside it, the checkpoint is read with
`openpi.models.model.restore_params` (the params item of an orbax checkpoint, with nnx's trailing "value" removed)
and written as one safetensors file whose names are the param tree's paths joined by "/" (e.g.
`PaliGemma/llm/layers/attn/q_einsum_1/w`; scanned layers stay stacked). `acot` recognises both trees
(`openpi_jax`, `official_acot`) and unstacks / reshapes them on load:

    .venv/bin/python scripts/convert_jax_checkpoint.py CHECKPOINT/params pi05_base.safetensors
    acot load-report --model acot pi05_base.safetensors --size paper
    acot train ... --init-from pi05_base.safetensors        (or: acot import ...)

CHECKPOINT may be the step folder (with params/ inside) or its params/ folder. Tensors keep their stored dtype
(float32 or bfloat16) unless --float32. LoRA factors (openpi's `lora_a` / `lora_b`, `*_lora_a` / `*_lora_b`) are
kept; the tree does not hold their alpha, so the file's metadata records it under `lora` per expert that has LoRA
factors (JSON {suffix: {"alpha", "rslora"}}, "" the VLM, "_1" / "_2" the experts) from --lora-alpha-llm /
--lora-alpha-expert (default openpi's gemma_2b_lora 16 and gemma_300m_lora 32) and --lora-rslora-*; `acot` folds
them into the dense weights on load. Tested on the tiny orbax checkpoints that `scripts/official_acot_golden.py
--check-convert` and `scripts/openpi_jax_golden.py` write; no real checkpoint is available here.
"""

from __future__ import annotations

import argparse
import json
import re
import struct
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import official_acot_golden as golden  # noqa: E402  (the side venv and the extraction of the official modules)

# The attention einsums' LoRA factors, whose scaling needs an alpha (the FeedForward's are added unscaled).
LORA_EINSUM = re.compile(r"PaliGemma/llm/layers/attn/(?:q_einsum|kv_einsum|qkv_einsum|attn_vec_einsum)(_\d+)?/lora_a")


def outer(args: argparse.Namespace) -> None:
    venv = Path(args.venv).expanduser()
    python = golden.ensure_venv(venv)
    official_src, _ = golden.extract_official(Path(args.official), venv.parent)
    cmd = [str(python), __file__, "--inner", str(Path(args.checkpoint).resolve()), str(Path(args.out).resolve())]
    cmd += [f"--lora-alpha-llm={args.lora_alpha_llm}", f"--lora-alpha-expert={args.lora_alpha_expert}"]
    cmd += ["--lora-rslora-llm"] * args.lora_rslora_llm + ["--lora-rslora-expert"] * args.lora_rslora_expert
    subprocess.run(cmd + (["--float32"] if args.float32 else []), check=True, env=golden.side_env(official_src))


def lora_metadata(names, args: argparse.Namespace) -> dict[str, str]:
    """{"lora": JSON} for the experts (by param-name suffix) that have LoRA einsum factors; {} without any."""
    suffixes = sorted({m.group(1) or "" for n in names if (m := LORA_EINSUM.fullmatch(n))})
    if not suffixes:
        return {}
    config = {s: {"alpha": args.lora_alpha_expert if s else args.lora_alpha_llm,
                  "rslora": args.lora_rslora_expert if s else args.lora_rslora_llm} for s in suffixes}  # fmt: skip
    return {"lora": json.dumps(config, sort_keys=True)}


def write_safetensors(tensors: dict, path: Path, metadata: dict[str, str]) -> None:
    """A safetensors file written tensor by tensor (no second copy of a multi-GB tree in memory), to a temporary
    name renamed into place at the end; bfloat16 arrays (ml_dtypes) are stored as BF16, which safetensors' numpy
    writer does not know."""
    import numpy as np

    codes = {"float32": "F32", "float16": "F16", "bfloat16": "BF16", "float64": "F64", "int32": "I32",
             "int64": "I64", "bool": "BOOL", "uint8": "U8"}  # fmt: skip
    header, offset = {"__metadata__": {"format": "JAX params, '/'-joined flax paths", **metadata}}, 0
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
    tmp = path.with_name(path.name + ".partial")
    with open(tmp, "wb") as f:
        f.write(struct.pack("<Q", len(blob)) + blob)
        for name in sorted(tensors):
            f.write(np.ascontiguousarray(tensors[name]).tobytes())
    tmp.replace(path)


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
    metadata = lora_metadata(flat, args)
    write_safetensors(flat, out, metadata)
    total = sum(a.size for a in flat.values())
    lora = f", LoRA {metadata['lora']}" if metadata else ""
    print(f"wrote {out}: {len(flat)} tensors, {total / 1e6:.1f}M values{lora}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="orbax checkpoint: a step folder with params/, or the params/ folder")
    parser.add_argument("out", help="the safetensors file to write")
    parser.add_argument("--float32", action="store_true", help="store every float tensor as float32")
    parser.add_argument("--lora-alpha-llm", type=float, default=16.0, help="LoRA alpha of the VLM (gemma_2b_lora: 16)")
    parser.add_argument("--lora-alpha-expert", type=float, default=32.0,
                        help="LoRA alpha of the action expert(s) (gemma_300m_lora: 32)")  # fmt: skip
    parser.add_argument("--lora-rslora-llm", action="store_true", help="the VLM's LoRA is rank-stabilized")
    parser.add_argument("--lora-rslora-expert", action="store_true", help="the experts' LoRA is rank-stabilized")
    parser.add_argument("--official", default=golden.DEFAULT_OFFICIAL,
                        help="where restore_params comes from: an official ACoT-VLA checkout or git dir")  # fmt: skip
    parser.add_argument("--venv", default=str(golden.DEFAULT_VENV), help="side venv (created if missing)")
    parser.add_argument("--inner", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    (inner if args.inner else outer)(args)


if __name__ == "__main__":
    sys.exit(main())
