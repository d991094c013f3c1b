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

With --rtc it writes tests/fixtures/lerobot_pi05_rtc_tiny/ instead (meta.json, golden.safetensors): LeRobot's guided
real-time chunking (policies/rtc, RTCProcessor) on the policy LeRobot's from_pretrained reads from
lerobot_pi05_tiny/ (which must exist), on that fixture's inputs and sampling noise. For each case of RTC_CASES (a
delay, an execution horizon, a guidance cap, a prefix schedule, a previous chunk of a given length and width, drawn
from a seeded generator) `PI05Pytorch.sample_actions(..., inference_delay=, prev_chunk_left_over=,
execution_horizon=)` -> `<case>.actions`; the first case also through `predict_action_chunk` (`<case>.policy_actions`)
and with the RTC debug tracker on, whose per-step guidance weight, prefix weights, error and correction are kept
(`<case>.steps.*`); and `RTCProcessor.get_prefix_weights` on a table of (delay, horizon, total, schedule).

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
DEFAULT_RTC_OUT = ROOT / "tests" / "fixtures" / "lerobot_pi05_rtc_tiny"
# name -> inference delay, execution horizon, max guidance weight, prefix schedule, previous chunk (steps, dims):
# shorter and narrower than the chunk (10 x 8) where LeRobot zero-pads it, and horizons it caps at the remainder.
RTC_CASES = {
    "linear": dict(delay=3, horizon=8, max_weight=10.0, schedule="LINEAR", prev_steps=7, prev_dims=6),
    "exp": dict(delay=2, horizon=10, max_weight=5.0, schedule="EXP", prev_steps=10, prev_dims=8),
    "zeros": dict(delay=4, horizon=6, max_weight=10.0, schedule="ZEROS", prev_steps=8, prev_dims=8),
    "ones": dict(delay=1, horizon=5, max_weight=2.0, schedule="ONES", prev_steps=9, prev_dims=7),
    "delay0": dict(delay=0, horizon=10, max_weight=10.0, schedule="LINEAR", prev_steps=10, prev_dims=8),
}
PREFIX_WEIGHT_SHAPES = ((0, 5, 10), (3, 8, 10), (3, 3, 10), (5, 3, 10), (2, 12, 10), (0, 0, 4))  # delay, horizon, total
PREFIX_WEIGHT_TABLE = [(*shape, s) for s in ("ZEROS", "ONES", "LINEAR", "EXP") for shape in PREFIX_WEIGHT_SHAPES]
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
    env = dict(os.environ, HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1")
    if args.rtc:
        out = DEFAULT_RTC_OUT if args.out == str(DEFAULT_OUT) else out
        if not (DEFAULT_OUT / "model.safetensors").is_file():
            raise SystemExit(f"--rtc reads the policy of {DEFAULT_OUT}: make it first (without --rtc)")
        meta = {
            "what": "LeRobot 0.6.1 guided RTC (RTCProcessor) on the PI05Policy of lerobot_pi05_tiny/; made by "
            "scripts/lerobot_golden.py --rtc",
            "weights_and_inputs": str(DEFAULT_OUT.relative_to(ROOT)),
            "num_steps": NUM_STEPS,
            "seed": SEED,
            "cases": RTC_CASES,
            "prefix_weight_table": PREFIX_WEIGHT_TABLE,
        }
        sidevenv.run_inner(python, __file__, out, meta, env, "--rtc")
    else:
        sidevenv.run_inner(python, __file__, out, meta, env)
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


def inner_rtc(args: argparse.Namespace) -> None:
    import importlib.metadata

    import safetensors.torch
    import torch
    from lerobot.configs import RTCAttentionSchedule
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy
    from lerobot.policies.rtc.configuration_rtc import RTCConfig
    from lerobot.policies.rtc.modeling_rtc import RTCProcessor

    torch.set_num_threads(1)
    out = Path(args.out)
    meta = sidevenv.read_meta(out)
    source = ROOT / meta["weights_and_inputs"]
    patch_lerobot(sidevenv.read_meta(source)["config"])
    x = safetensors.torch.load_file(str(source / "golden.safetensors"))
    policy = PI05Policy.from_pretrained(str(source), local_files_only=True).eval()
    model, cfg = policy.model, sidevenv.read_meta(source)["config"]
    keys = cfg["image_keys"]
    images, masks = [x[f"images.{k}"] for k in keys], [x[f"image_masks.{k}"] for k in keys]
    batch = {f"observation.images.{k}": x[f"pixels.{k}"] for k in keys}
    batch |= {"observation.language.tokens": x["tokens"], "observation.language.attention_mask": x["token_mask"]}
    gen = torch.Generator().manual_seed(SEED + 1)
    golden = {}
    for i, (name, case) in enumerate(meta["cases"].items()):
        prev = torch.randn(x["sample_noise"].shape[0], case["prev_steps"], case["prev_dims"], generator=gen)
        policy.config.rtc_config = RTCConfig(execution_horizon=case["horizon"], max_guidance_weight=case["max_weight"],
                                             prefix_attention_schedule=RTCAttentionSchedule(case["schedule"]),
                                             debug=i == 0)  # fmt: skip
        policy.init_rtc_processor()
        rtc = dict(inference_delay=case["delay"], prev_chunk_left_over=prev, execution_horizon=case["horizon"])
        golden[f"{name}.prev_chunk"] = prev
        noise = x["sample_noise"].clone()
        golden[f"{name}.actions"] = model.sample_actions(images, masks, x["tokens"], x["token_mask"], noise=noise,
                                                         num_steps=NUM_STEPS, **rtc)  # fmt: skip
        if i == 0:
            steps = sorted(policy.rtc_processor.get_all_debug_steps(), key=lambda s: -float(s.time))
            if len(steps) != NUM_STEPS:
                raise RuntimeError(f"the RTC tracker kept {len(steps)} steps, expected {NUM_STEPS}")
            golden[f"{name}.steps.time"] = torch.tensor([float(s.time) for s in steps], dtype=torch.float64)
            for field in ("guidance_weight", "weights", "err", "correction"):
                golden[f"{name}.steps.{field}"] = torch.stack([torch.as_tensor(getattr(s, field)) for s in steps])
            policy.config.rtc_config.debug = False
            policy.init_rtc_processor()
            policy.reset()
            golden[f"{name}.policy_actions"] = policy.predict_action_chunk(batch, noise=x["sample_noise"].clone(),
                                                                           **rtc)  # fmt: skip
    processor = RTCProcessor(RTCConfig())
    for j, (d, h, n, schedule) in enumerate(meta["prefix_weight_table"]):
        processor.rtc_config.prefix_attention_schedule = RTCAttentionSchedule(schedule)
        golden[f"prefix_weights.{j}"] = processor.get_prefix_weights(d, h, n)
    tensors = {k: v.detach().contiguous() for k, v in golden.items()}
    safetensors.torch.save_file(tensors, str(out / "golden.safetensors"))
    meta |= {"versions": {p: importlib.metadata.version(p) for p in PACKAGES}, "python": sys.version.split()[0]}
    sidevenv.write_meta(out, meta)


def main() -> None:
    parser = sidevenv.arguments(__doc__, DEFAULT_VENV, DEFAULT_OUT)
    parser.add_argument("--python", default=None, help="Python >= 3.12 for a new side venv (default pyenv 3.12.1)")
    parser.add_argument("--rtc", action="store_true", help="write lerobot_pi05_rtc_tiny/ (LeRobot's guided RTC)")
    args = parser.parse_args()
    if args.inner:
        (inner_rtc if args.rtc else inner)(args)
    else:
        outer(args)


if __name__ == "__main__":
    sys.exit(main())
