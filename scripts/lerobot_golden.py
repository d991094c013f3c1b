"""Regenerate tests/fixtures/lerobot_pi05_tiny/: what LeRobot's own `pi05` policy computes on seeded random weights.

Side venv: the first run creates one under ~/.cache/acot/lerobot-venv (override with --venv or $ACOT_LEROBOT_VENV):
Python 3.12 (pyenv's 3.12.1, or --python), `pip install 'lerobot[pi]==0.6.1'` (the `pi` extra is what LeRobot's
pi0 / pi0.5 policies need: transformers>=5.4,<5.6 and scipy; it pulls torch 2.11 with CUDA wheels, ~5 GB, and runs
on CPU). The script then re-runs itself inside the side venv, where LeRobot's `PI05Policy` is built at the fixture
geometry (the one scripts/openpi_golden.py uses), and writes:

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
import json
import os
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from openpi_golden import _run, fixture_config, fixture_overrides, randomize  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_VENV = Path(os.environ.get("ACOT_LEROBOT_VENV", Path.home() / ".cache" / "acot" / "lerobot-venv"))
DEFAULT_OUT = ROOT / "tests" / "fixtures" / "lerobot_pi05_tiny"
LEROBOT = "0.6.1"
SEED = 0
NUM_STEPS = 10
BATCH = 2
PACKAGES = ("lerobot", "torch", "transformers", "safetensors", "huggingface_hub", "numpy")


# ------------------------------------------------------------------------------------------------ outer: setup
def find_python312() -> str:
    try:
        root = _run(["pyenv", "root"])
    except (subprocess.CalledProcessError, FileNotFoundError):
        root = str(Path.home() / ".pyenv")
    candidate = Path(root) / "versions" / "3.12.1" / "bin" / "python"
    if candidate.is_file():
        return str(candidate)
    for name in ("python3.12", "python3.13"):
        try:
            return _run(["which", name])
        except subprocess.CalledProcessError:
            continue
    raise SystemExit("lerobot >= 0.5 needs Python >= 3.12: none found; pass --python")


def ensure_venv(venv: Path, python: str | None) -> Path:
    exe = venv / "bin" / "python"
    if not exe.exists():
        _run([python or find_python312(), "-m", "venv", str(venv)])
    try:
        _run([str(exe), "-c", f"import lerobot.policies.pi05, importlib.metadata as m; "
                              f"assert m.version('lerobot') == '{LEROBOT}'"])  # fmt: skip
    except subprocess.CalledProcessError:
        _run([str(exe), "-m", "pip", "install", "-q", f"lerobot[pi]=={LEROBOT}"])
    return exe


def outer(args: argparse.Namespace) -> None:
    import time

    start = time.perf_counter()
    venv = Path(args.venv).expanduser()
    venv.parent.mkdir(parents=True, exist_ok=True)
    python = ensure_venv(venv, args.python)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    overrides = {k: v.__dict__ if hasattr(v, "__dict__") else v for k, v in fixture_overrides().items()}
    meta = {
        "what": "LeRobot PI05Policy (fp32) on seeded random weights, saved by its save_pretrained; made by "
        "scripts/lerobot_golden.py",
        "config": fixture_config().to_dict(),
        "overrides_of_make_config_pi05_tiny": overrides,
        "num_steps": NUM_STEPS,
        "seed": SEED,
        "batch": BATCH,
    }
    (out / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")
    env = dict(os.environ, HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1")
    subprocess.run([str(python), __file__, "--inner", "--out", str(out)], check=True, env=env)
    sizes = {p.name: p.stat().st_size for p in sorted(out.iterdir())}
    print(f"wrote {out}: {sizes} ({sum(sizes.values()) / 1e6:.2f} MB) in {time.perf_counter() - start:.1f} s")


# ------------------------------------------------------------------------------------------------ inner: LeRobot
def patch_lerobot(cfg: dict) -> None:
    """Fixture sizes for LeRobot's pi05 (see the module docstring)."""
    import lerobot.policies.pi05.modeling_pi05 as pi05

    llm, expert, vision = cfg["llm"], cfg["head_expert"], cfg["vision"]
    keys = ("width", "depth", "mlp_dim", "num_heads", "num_kv_heads", "head_dim")
    sizes = {"gemma_2b": llm, "gemma_300m": expert}

    def get_gemma_config(variant: str):
        if variant not in sizes:
            raise ValueError(f"lerobot_golden: variant {variant!r} is not one of the fixture's {sorted(sizes)}")
        return pi05.GemmaConfig(**{k: sizes[variant][k] for k in keys})

    real_paligemma, real_gemma = pi05.PaliGemmaForConditionalGenerationWithPiGemma, pi05.PiGemmaForCausalLM

    def paligemma(config):
        v = config.vision_config
        v.hidden_size, v.intermediate_size = vision["width"], vision["mlp_dim"]
        v.num_hidden_layers, v.num_attention_heads = vision["depth"], vision["num_heads"]
        v.patch_size, v.image_size = vision["patch_size"], vision["image_size"]
        v.projection_dim = llm["width"]
        config.text_config.vocab_size = llm["vocab_size"]
        config._vocab_size = llm["vocab_size"]  # noqa: SLF001
        return real_paligemma(config=config)

    def gemma(config):
        config.vocab_size = llm["vocab_size"]  # only sizes the expert's unused lm_head
        return real_gemma(config=config)

    pi05.get_gemma_config = get_gemma_config
    pi05.PaliGemmaForConditionalGenerationWithPiGemma = paligemma
    pi05.PiGemmaForCausalLM = gemma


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

    import safetensors.torch
    import torch

    torch.set_num_threads(1)
    out = Path(args.out)
    meta = json.loads((out / "meta.json").read_text())
    cfg = meta["config"]
    patch_lerobot(cfg)
    torch.manual_seed(SEED)
    policy = build_policy(cfg)
    model = policy.model  # PI05Pytorch
    gen = torch.Generator().manual_seed(SEED)
    randomize(policy, gen)
    pg = model.paligemma_with_expert.paligemma
    tied = pg.lm_head.weight.data_ptr() == pg.model.language_model.embed_tokens.weight.data_ptr()

    keys = cfg["image_keys"]
    b, size, horizon, adim = BATCH, cfg["vision"]["image_size"], cfg["head"]["horizon"], cfg["action_dim"]
    length, vocab = cfg["max_token_len"], cfg["llm"]["vocab_size"]
    pixels = {k: torch.rand(b, 3, size, size, generator=gen) for k in keys}  # [0, 1], as LeRobot's datasets give
    images = {k: v * 2.0 - 1.0 for k, v in pixels.items()}  # what its _preprocess_images makes of them
    image_masks = {k: torch.ones(b, dtype=torch.bool) for k in keys}
    image_masks[keys[-1]][1] = False  # model level: sample 1 lacks its last camera
    valid = torch.tensor([length - 2, length // 2])
    token_mask = torch.arange(length)[None, :] < valid[:, None]
    tokens = torch.randint(1, vocab, (b, length), generator=gen) * token_mask  # padding id 0, as tokenizers pad
    actions = torch.randn(b, horizon, adim, generator=gen)
    noise = torch.randn(b, horizon, adim, generator=gen)
    time = torch.tensor([0.3, 0.85])
    sample_noise = torch.randn(b, horizon, adim, generator=gen)

    velocities: list[torch.Tensor] = []
    model.action_out_proj.register_forward_hook(lambda mod, inp, output: velocities.append(output.detach().clone()))
    caches = []
    pwe = model.paligemma_with_expert
    joint_forward = pwe.forward

    def forward(*a, **kw):
        result = joint_forward(*a, **kw)
        if kw["inputs_embeds"][1] is None:  # the prefill of sample_actions: its key/value cache
            caches.append([(k.clone(), v.clone()) for k, v, *_ in result[1]])
        return result

    pwe.forward = forward
    image_list, mask_list = [images[k] for k in keys], [image_masks[k] for k in keys]
    with torch.no_grad():
        loss = model.forward(image_list, mask_list, tokens, token_mask, actions, noise, time)
    (v_t,) = velocities
    velocities.clear()
    sampled = model.sample_actions(image_list, mask_list, tokens, token_mask, noise=sample_noise.clone(),
                                   num_steps=NUM_STEPS)  # fmt: skip
    if len(velocities) != NUM_STEPS or len(caches) != 1:
        raise RuntimeError(f"expected {NUM_STEPS} denoising steps and 1 prefill: {len(velocities)}, {len(caches)}")
    sample_velocities = torch.stack(velocities, dim=1)  # "b step t a"
    cache = caches[0]

    # Policy level: LeRobot's public entry points on a batch of its own keys (every camera present).
    batch = {f"observation.images.{k}": pixels[k] for k in keys}
    batch |= {"observation.language.tokens": tokens, "observation.language.attention_mask": token_mask}
    velocities.clear()
    policy.reset()
    policy_actions = policy.predict_action_chunk(batch, noise=sample_noise.clone())
    model.sample_noise = lambda shape, device: noise.clone()
    model.sample_time = lambda bsize, device: time.clone()
    velocities.clear()
    with torch.no_grad():
        policy_loss, _ = policy.forward(batch | {"action": actions}, reduction="none")
    (policy_v_t,) = velocities
    del model.sample_noise, model.sample_time

    golden = {f"images.{k}": v for k, v in images.items()}
    golden |= {f"pixels.{k}": v for k, v in pixels.items()}
    golden |= {f"image_masks.{k}": v for k, v in image_masks.items()}
    golden |= {
        "tokens": tokens,
        "token_mask": token_mask,
        "actions": actions,
        "noise": noise,
        "time": time,
        "x_t": time[:, None, None] * noise + (1 - time[:, None, None]) * actions,  # as LeRobot's forward forms it
        "v_t": v_t,
        "loss": loss,
        "sample_noise": sample_noise,
        "sample_actions": sampled,
        "sample_velocities": sample_velocities,
        "policy_actions": policy_actions,
        "policy_v_t": policy_v_t,
        "policy_loss": policy_loss,
    }
    for i, (k, v) in enumerate(cache):
        golden[f"prefix_keys.{i}"], golden[f"prefix_values.{i}"] = k, v
    if len(cache) != cfg["llm"]["depth"]:
        raise RuntimeError(f"prefill cache has {len(cache)} layers, the VLM {cfg['llm']['depth']}")
    golden = {k: v.detach().contiguous() for k, v in golden.items()}

    policy.save_pretrained(out)  # LeRobot's own writer: config.json + model.safetensors
    safetensors.torch.save_file(golden, str(out / "golden.safetensors"))

    # LeRobot must read its own save back to the same policy (with the same patched sizes).
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    again = PI05Policy.from_pretrained(str(out), local_files_only=True).eval()
    again.reset()
    again_actions = again.predict_action_chunk(batch, noise=sample_noise.clone())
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
    (out / "meta.json").write_text(json.dumps(meta, indent=1) + "\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--venv", default=str(DEFAULT_VENV), help="side venv (created if missing)")
    parser.add_argument("--python", default=None, help="Python >= 3.12 for a new side venv (default pyenv 3.12.1)")
    parser.add_argument("--out", default=str(DEFAULT_OUT), help="fixture folder")
    parser.add_argument("--inner", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    (inner if args.inner else outer)(args)


if __name__ == "__main__":
    sys.exit(main())
