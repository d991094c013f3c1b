"""Regenerate tests/fixtures/lerobot_pi05_tiny/: what LeRobot's own `pi05` policy computes on seeded random weights.

Side venv: the first run creates one under ~/.cache/acot/lerobot-venv (override with --venv or $ACOT_LEROBOT_VENV):
Python 3.12 (pyenv's 3.12.1, or --python), `pip install 'lerobot[pi]==0.6.1'` (the `pi` extra is what LeRobot's
pi0 / pi0.5 policies need: transformers>=5.4,<5.6 and scipy; it pulls torch 2.11 with CUDA wheels, ~5 GB, and runs
on CPU). The script then re-runs itself inside the side venv, where LeRobot's `PI05Policy` is built at the fixture
geometry and on the inputs of scripts/openpi_golden.py, and writes:

    config.json          LeRobot's PI05Config, as its save_pretrained writes it
    model.safetensors    LeRobot's state dict, as its save_pretrained writes it (`model.` + openpi's names)
    golden.safetensors   inputs and outputs (below)
    meta.json            our ModelConfig dict, the overrides of make_config("pi05", "tiny"), versions

Run with the project's python:  .venv/bin/python scripts/lerobot_golden.py [--venv DIR] [--python PY] [--out DIR]

What LeRobot computes, on fixed inputs (its normalization and tokenizer processors are bypassed: it gets token ids
with their mask, images and actions already in model space):
  * model level, `PI05Pytorch` (what the policy wraps): images in [-1, 1], per-sample image masks (sample 1 lacks
    its last camera), padded tokens; `forward` at a given (noise, t) -> the velocity (action_out_proj's output) and
    the element-wise loss; `sample_actions` with fixed noise and 10 steps -> actions, the per-step velocities, and
    the prefix keys (after RoPE) / values of every layer from its prefill cache.
  * policy level, `PI05Policy`: images in [0, 1] under `observation.images.<camera>` (its `_preprocess_images`
    maps them to [-1, 1]; every camera present), `observation.language.tokens` / `.attention_mask`;
    `predict_action_chunk(batch, noise=...)` and `forward(batch)` with its noise / time samplers replaced by the
    fixed tensors -> actions, velocity and per-sample loss.
  * the saved folder is read back with LeRobot's own `PI05Policy.from_pretrained` and must give the same actions.

What is patched around LeRobot (its model code itself runs unchanged):
  * `get_gemma_config` returns the fixture's sizes for the two variant names PI05Config accepts: "gemma_2b" stands
    for the fixture's VLM and "gemma_300m" for its action expert (config.json keeps those names).
  * `PaliGemmaWithExpertModel` hard-codes the vocab (257152) and SigLIP So400m/14 sizes; the two model
    constructors it calls are wrapped so the configs get the fixture's vocab and SigLIP sizes first.
  * LeRobot's joint attention reshapes to `8 * head_dim` (as openpi), so the fixture uses 8 heads.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import sidevenv  # noqa: E402  (the side venv, meta.json and the re-run inside the venv)

# openpi_golden.py's geometry, inputs and model-level golden: LeRobot's pi05 is a port of openpi's PyTorch pi0.5.
from openpi_golden import (  # noqa: E402
    BATCH,
    GEMMA_SIZES,
    NUM_STEPS,
    SEED,
    fixture_config,
    fixture_inputs,
    fixture_overrides,
    golden_tensors,
    randomize,
    record_passes,
    resize_constructors,
    save_golden,
)

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_VENV = sidevenv.default_venv("ACOT_LEROBOT_VENV", "lerobot-venv")
DEFAULT_OUT = ROOT / "tests" / "fixtures" / "lerobot_pi05_tiny"
LEROBOT = "0.6.1"
PACKAGES = ("lerobot", "torch", "transformers", "safetensors", "huggingface_hub", "numpy")


# ------------------------------------------------------------------------------------------------ outer: setup
def find_python312() -> str:
    try:
        root = sidevenv.run(["pyenv", "root"])
    except (subprocess.CalledProcessError, FileNotFoundError):
        root = str(Path.home() / ".pyenv")
    candidate = Path(root) / "versions" / "3.12.1" / "bin" / "python"
    if candidate.is_file():
        return str(candidate)
    for name in ("python3.12", "python3.13"):
        try:
            return sidevenv.run(["which", name])
        except subprocess.CalledProcessError:
            continue
    raise SystemExit("lerobot >= 0.5 needs Python >= 3.12: none found; pass --python")


def outer(args: argparse.Namespace) -> None:
    start = time.perf_counter()
    check = f"import lerobot.policies.pi05, importlib.metadata as m; assert m.version('lerobot') == '{LEROBOT}'"
    python = sidevenv.ensure_venv(Path(args.venv).expanduser(), check, [f"lerobot[pi]=={LEROBOT}"],
                                  python=lambda: args.python or find_python312())  # fmt: skip
    meta = sidevenv.fixture_meta(
        "LeRobot PI05Policy (fp32) on seeded random weights, saved by its save_pretrained; made by "
        "scripts/lerobot_golden.py",
        fixture_config(), "pi05", fixture_overrides(), num_steps=NUM_STEPS, seed=SEED, batch=BATCH,
    )  # fmt: skip
    out = Path(args.out)
    sidevenv.run_inner(python, __file__, out, meta, dict(os.environ, HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1"))
    sidevenv.report(out, start)


# ------------------------------------------------------------------------------------------------ inner: LeRobot
def patch_lerobot(cfg: dict) -> None:
    """Fixture sizes for LeRobot's pi05 (see the module docstring)."""
    import lerobot.policies.pi05.modeling_pi05 as pi05

    sizes = {"gemma_2b": cfg["llm"], "gemma_300m": cfg["head_expert"]}

    def get_gemma_config(variant: str):
        if variant not in sizes:
            raise ValueError(f"lerobot_golden: variant {variant!r} is not one of the fixture's {sorted(sizes)}")
        return pi05.GemmaConfig(**{k: sizes[variant][k] for k in GEMMA_SIZES})

    pi05.get_gemma_config = get_gemma_config
    resize_constructors(pi05, "PaliGemmaForConditionalGenerationWithPiGemma", "PiGemmaForCausalLM", cfg)


def build_policy(cfg: dict):
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    size, horizon, adim = cfg["vision"]["image_size"], cfg["head"]["horizon"], cfg["action_dim"]
    config = PI05Config(
        paligemma_variant="gemma_2b",  # = the fixture's VLM (get_gemma_config is patched)
        action_expert_variant="gemma_300m",  # = the fixture's action expert
        dtype="float32",
        chunk_size=horizon,
        n_action_steps=horizon,
        max_action_dim=adim,
        max_state_dim=adim,
        num_inference_steps=NUM_STEPS,
        image_resolution=(size, size),
        tokenizer_max_length=cfg["max_token_len"],
        device="cpu",
        push_to_hub=False,
        input_features={
            f"observation.images.{k}": PolicyFeature(type=FeatureType.VISUAL, shape=(3, size, size))
            for k in cfg["image_keys"]
        },
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(adim,))},
    )
    return PI05Policy(config).eval()


def inner(args: argparse.Namespace) -> None:
    import importlib.metadata

    import safetensors
    import torch

    torch.set_num_threads(1)
    out = Path(args.out)
    meta = sidevenv.read_meta(out)
    cfg = meta["config"]
    patch_lerobot(cfg)
    torch.manual_seed(SEED)
    policy = build_policy(cfg)
    model = policy.model  # PI05Pytorch
    gen = torch.Generator().manual_seed(SEED)
    randomize(policy, gen)
    pg = model.paligemma_with_expert.paligemma
    tied = pg.lm_head.weight.data_ptr() == pg.model.language_model.embed_tokens.weight.data_ptr()

    # Model level: PI05Pytorch on images in [-1, 1], per-sample image masks, padded tokens.
    keys = cfg["image_keys"]
    x = fixture_inputs(cfg, gen)  # pixels in [0, 1] as LeRobot's datasets give; images as _preprocess_images maps them
    velocities, prefills = record_passes(model)
    image_list, mask_list = [x["images"][k] for k in keys], [x["image_masks"][k] for k in keys]
    with torch.no_grad():
        loss = model.forward(image_list, mask_list, x["tokens"], x["token_mask"], x["actions"], x["noise"], x["time"])
    (v_t,) = velocities
    velocities.clear()
    sampled = model.sample_actions(image_list, mask_list, x["tokens"], x["token_mask"],
                                   noise=x["sample_noise"].clone(), num_steps=NUM_STEPS)  # fmt: skip
    golden = golden_tensors(cfg, x, v_t, loss, sampled, velocities, prefills)
    golden |= {f"pixels.{k}": v for k, v in x["pixels"].items()}

    # Policy level: LeRobot's public entry points on a batch of its own keys (every camera present).
    batch = {f"observation.images.{k}": x["pixels"][k] for k in keys}
    batch |= {"observation.language.tokens": x["tokens"], "observation.language.attention_mask": x["token_mask"]}
    velocities.clear()
    policy.reset()
    policy_actions = policy.predict_action_chunk(batch, noise=x["sample_noise"].clone())
    model.sample_noise = lambda shape, device: x["noise"].clone()
    model.sample_time = lambda bsize, device: x["time"].clone()
    velocities.clear()
    with torch.no_grad():
        policy_loss, _ = policy.forward(batch | {"action": x["actions"]}, reduction="none")
    (policy_v_t,) = velocities
    del model.sample_noise, model.sample_time
    golden |= {"policy_actions": policy_actions, "policy_v_t": policy_v_t, "policy_loss": policy_loss}

    policy.save_pretrained(out)  # LeRobot's own writer: config.json + model.safetensors
    save_golden(golden, out)

    # LeRobot must read its own save back to the same policy (with the same patched sizes).
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    again = PI05Policy.from_pretrained(str(out), local_files_only=True).eval()
    again.reset()
    again_actions = again.predict_action_chunk(batch, noise=x["sample_noise"].clone())
    if not torch.equal(again_actions, policy_actions):
        diff = (again_actions - policy_actions).abs().max().item()
        raise RuntimeError(f"LeRobot's from_pretrained of its own save predicts other actions (max |diff| {diff})")
    stored = safetensors.safe_open(str(out / "model.safetensors"), framework="pt")
    meta |= {
        "versions": {p: importlib.metadata.version(p) for p in PACKAGES},
        "python": sys.version.split()[0],
        "lm_head_tied_to_embed_tokens": tied,
        "model_safetensors_metadata": stored.metadata(),
        "policy_level_inputs": "pixels.<camera> in [0, 1] under observation.images.<camera> (images.<camera> = "
        "pixels * 2 - 1), every camera present; tokens / token_mask as observation.language.*",
    }
    sidevenv.write_meta(out, meta)


def main() -> None:
    parser = sidevenv.arguments(__doc__, DEFAULT_VENV, DEFAULT_OUT)
    parser.add_argument("--python", default=None, help="Python >= 3.12 for a new side venv (default pyenv 3.12.1)")
    args = parser.parse_args()
    (inner if args.inner else outer)(args)


if __name__ == "__main__":
    sys.exit(main())
