"""Regenerate tests/fixtures/openpi_pi05_tiny/: what openpi's own PyTorch pi0.5 computes on seeded random weights.

Side venv: the first run creates one under ~/.cache/acot/openpi-venv (override with --venv or $ACOT_OPENPI_VENV):
Python 3.11, torch==2.13.0, transformers==4.53.2 with openpi's `transformers_replace/` copied over it, numpy and
safetensors. openpi's `src/openpi/models_pytorch` is extracted into that venv from --openpi (a checkout or a bare git
dir; default the local mirror), plus small shims for the JAX modules it imports. The script then re-runs itself
inside the side venv, where openpi's `PI0Pytorch(pi05=True)` is built at the fixture geometry, and writes:

    model.safetensors    openpi's state dict, saved as openpi's converter saves it (safetensors.torch.save_model:
                         the tied PaliGemma embed_tokens / lm_head is one tensor plus an alias in the metadata)
    golden.safetensors   inputs and outputs: images, masks, tokens, x_t, t, v_t, loss, noise, sampled actions,
                         the per-step velocities of sampling and the per-layer prefix keys (after RoPE) / values
    meta.json            our ModelConfig dict, the overrides of make_config("pi05", "tiny"), openpi commit, versions

Run with the project's python:  .venv/bin/python scripts/openpi_golden.py [--openpi PATH] [--venv DIR] [--out DIR]

What is patched around openpi (its model code itself runs unchanged):
  * `openpi.models.gemma` (JAX) is a shim whose get_config returns the fixture's Gemma sizes.
  * `PaliGemmaWithExpertModel` hard-codes the vocab (257152) and SigLIP So400m/14 at 224 px; the two transformers
    constructors it calls are wrapped so the configs get the fixture's vocab and SigLIP sizes first.
  * `openpi.shared.image_tools` (JAX) is a shim: images come at the fixture's resolution, so nothing is resized.
  * `_preprocess_observation` runs openpi's preprocessing with train=False (the training augmentations are random
    data transforms, not the model) and the fixture's camera names and resolution.
  * openpi's joint attention reshapes to `8 * head_dim` (gemma_pytorch.py), so the fixture uses 8 heads.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import sidevenv  # noqa: E402  (the side venv, the extraction, meta.json and the re-run inside the venv)

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OPENPI = "/work/.mirror/Physical-Intelligence+openpi/repo"
DEFAULT_VENV = sidevenv.default_venv("ACOT_OPENPI_VENV", "openpi-venv")
DEFAULT_OUT = ROOT / "tests" / "fixtures" / "openpi_pi05_tiny"
MODELS_PYTORCH = "src/openpi/models_pytorch"
TRANSFORMERS = "4.53.2"
TORCH = "2.13.0"
SEED = 0
NUM_STEPS = 10
BATCH = 2
GEMMA_SIZES = ("width", "depth", "mlp_dim", "num_heads", "num_kv_heads", "head_dim")


# ------------------------------------------------------------------------------------------------ fixture config
def fixture_overrides() -> dict:
    """make_config("pi05", "tiny") with these fields replaced: small enough for a ~1 MB fp32 fixture; 8 heads
    because openpi's joint attention hard-codes 8. Every field openpi's side reads is listed, so the fixture stays
    valid when the tiny preset's defaults change."""
    from acot.config import GemmaConfig, TrajectoryConfig, VisionConfig

    return {
        "image_keys": ("base_0_rgb", "wrist_0_rgb"),
        "action_dim": 8,
        "head": TrajectoryConfig(horizon=10, shift=1, num_steps=10),
        "vision": VisionConfig(width=32, depth=2, mlp_dim=64, num_heads=2, patch_size=14, image_size=56),
        "llm": GemmaConfig(width=64, depth=3, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=16, vocab_size=512),
        "head_expert": GemmaConfig(width=32, depth=3, mlp_dim=64, num_heads=8, num_kv_heads=1, head_dim=16),
        "max_token_len": 12,
    }


def fixture_config():
    import dataclasses

    from acot.config import make_config

    return dataclasses.replace(make_config("pi05", "tiny"), **fixture_overrides())


# ------------------------------------------------------------------------------------------------ outer: setup
def extract_openpi(source: Path, dest_root: Path) -> tuple[Path, str]:
    """openpi's models_pytorch (and transformers_replace) from a checkout or a bare git dir, with the shims of the
    JAX modules it imports -> (src dir for PYTHONPATH, commit)."""
    dest, commit = sidevenv.extract(source, dest_root, "openpi", [MODELS_PYTORCH],
                                    needed=[f"{MODELS_PYTORCH}/pi0_pytorch.py"], option="--openpi")  # fmt: skip
    write_shims(dest / "src" / "openpi")
    return dest / "src", commit


SHIM_GEMMA = '''"""Shim written by acot's scripts/openpi_golden.py for openpi.models.gemma (a JAX module):
only get_config, for the Gemma sizes the script registers in VARIANTS."""
import dataclasses


@dataclasses.dataclass(frozen=True)
class Config:
    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    num_kv_heads: int
    head_dim: int


VARIANTS: dict = {}


def get_config(variant):
    if variant not in VARIANTS:
        raise ValueError(f"shim openpi.models.gemma: unknown variant {variant!r}; registered: {sorted(VARIANTS)}")
    return VARIANTS[variant]
'''

SHIM_IMAGE_TOOLS = '''"""Shim written by acot's scripts/openpi_golden.py for openpi.shared.image_tools (JAX)."""


def resize_with_pad_torch(*args, **kwargs):
    raise NotImplementedError("the golden fixture feeds images at the model resolution: nothing may be resized")
'''


def write_shims(pkg: Path) -> None:
    for sub in ("", "models", "shared"):
        (pkg / sub).mkdir(parents=True, exist_ok=True)
        (pkg / sub / "__init__.py").write_text("")
    (pkg / "models" / "gemma.py").write_text(SHIM_GEMMA)
    (pkg / "shared" / "image_tools.py").write_text(SHIM_IMAGE_TOOLS)


def ensure_venv(venv: Path, openpi_src: Path, commit: str) -> Path:
    """-> the side venv's python: the pinned torch / transformers, with this openpi's transformers_replace over it."""
    check = (f"import torch, transformers, numpy, safetensors; assert torch.__version__.split('+')[0] == "
             f"'{TORCH}' and transformers.__version__ == '{TRANSFORMERS}'")  # fmt: skip
    python = sidevenv.ensure_venv(venv, check, [f"torch=={TORCH}", f"transformers=={TRANSFORMERS}", "numpy",
                                                "safetensors"])  # fmt: skip
    site = Path(
        sidevenv.run([str(python), "-c", "import os, transformers; print(os.path.dirname(transformers.__file__))"])
    )
    marker = venv / ".openpi-transformers-replace"
    if not marker.is_file() or marker.read_text() != commit:
        if marker.is_file():  # another openpi's files were copied over it: start from a clean transformers
            sidevenv.run([str(python), "-m", "pip", "install", "-q", "--force-reinstall", "--no-deps",
                          f"transformers=={TRANSFORMERS}"])  # fmt: skip
        replace = openpi_src / "openpi" / "models_pytorch" / "transformers_replace"
        shutil.copytree(replace, site, dirs_exist_ok=True)
        marker.write_text(commit)
    return python


def outer(args: argparse.Namespace) -> None:
    start = time.perf_counter()
    venv = Path(args.venv).expanduser()
    openpi_src, commit = extract_openpi(Path(args.openpi), venv)
    python = ensure_venv(venv, openpi_src, commit)
    meta = sidevenv.fixture_meta(
        "openpi PI0Pytorch (pi05=True, fp32) on seeded random weights, made by scripts/openpi_golden.py",
        fixture_config(), "pi05", fixture_overrides(), openpi_commit=commit, num_steps=NUM_STEPS, seed=SEED,
        batch=BATCH,
    )  # fmt: skip
    out = Path(args.out)
    sidevenv.run_inner(python, __file__, out, meta, dict(os.environ, PYTHONPATH=str(openpi_src)))
    sidevenv.report(out, start)


# ------------------------------------------------------------------------------------------------ inner: openpi
# randomize, resize_constructors, fixture_inputs, record_passes, golden_tensors and save_golden serve lerobot_golden.py:
# LeRobot's pi05 is a port of this PyTorch model, built there at the same geometry on the same inputs.
def randomize(model, generator) -> None:
    """Non-trivial values everywhere: no norm is identity, no adaRMS Dense is zero, no bias is zero."""
    import torch

    with torch.no_grad():
        for name, p in model.named_parameters():
            noise = torch.randn(p.shape, generator=generator, dtype=torch.float64)
            if "layer_norm" in name or "layernorm" in name or name.endswith("norm.weight") or ".norm." in name:
                if name.endswith(".dense.weight"):  # adaRMS: (scale, shift, gate) from the time embedding
                    value = noise * 0.5 / p.shape[1] ** 0.5
                elif name.endswith(".dense.bias"):
                    value = noise * 0.3
                elif name.endswith(".bias"):  # SigLIP LayerNorm
                    value = noise * 0.1
                elif "vision_tower" in name:  # SigLIP LayerNorm scale: y * w
                    value = 1.0 + 0.2 * noise
                else:  # Gemma RMSNorm: y * (1 + w)
                    value = 0.2 * noise
            elif name.endswith("embed_tokens.weight"):
                value = noise / p.shape[1] ** 0.5
            elif name.endswith("position_embedding.weight"):
                value = noise * 0.5
            elif name.endswith(".bias"):
                value = noise * 0.1
            elif p.ndim >= 2:
                value = noise / (p[0].numel()) ** 0.5
            else:
                raise RuntimeError(f"randomize: no rule for {name} {tuple(p.shape)}")
            p.copy_(value.to(p.dtype))


def resize_constructors(module, paligemma: str, gemma: str, cfg: dict) -> None:
    """PaliGemmaWithExpertModel hard-codes the vocab (257152) and SigLIP So400m/14: wrap the two transformers
    constructors it calls (module.<paligemma>, module.<gemma>) so that their configs get the fixture's sizes first."""
    llm, vision = cfg["llm"], cfg["vision"]
    real_paligemma, real_gemma = getattr(module, paligemma), getattr(module, gemma)

    def make_paligemma(config):
        v = config.vision_config
        v.hidden_size, v.intermediate_size = vision["width"], vision["mlp_dim"]
        v.num_hidden_layers, v.num_attention_heads = vision["depth"], vision["num_heads"]
        v.patch_size, v.image_size = vision["patch_size"], vision["image_size"]
        v.projection_dim = llm["width"]
        config.text_config.vocab_size = llm["vocab_size"]
        config._vocab_size = llm["vocab_size"]  # noqa: SLF001
        return real_paligemma(config=config)

    def make_gemma(config):
        config.vocab_size = llm["vocab_size"]  # only sizes the expert's unused lm_head
        return real_gemma(config=config)

    setattr(module, paligemma, make_paligemma)
    setattr(module, gemma, make_gemma)


def build_openpi(cfg: dict):
    import types

    import openpi.models.gemma as gemma_shim
    import openpi.models_pytorch.gemma_pytorch as gemma_pytorch
    import openpi.models_pytorch.pi0_pytorch as pi0_pytorch
    import openpi.models_pytorch.preprocessing_pytorch as preprocessing

    gemma_shim.VARIANTS["acot_fixture_llm"] = gemma_shim.Config(**{k: cfg["llm"][k] for k in GEMMA_SIZES})
    gemma_shim.VARIANTS["acot_fixture_expert"] = gemma_shim.Config(**{k: cfg["head_expert"][k] for k in GEMMA_SIZES})
    resize_constructors(gemma_pytorch, "PaliGemmaForConditionalGeneration", "GemmaForCausalLM", cfg)
    config = types.SimpleNamespace(
        pi05=True,
        paligemma_variant="acot_fixture_llm",
        action_expert_variant="acot_fixture_expert",
        dtype="float32",
        action_dim=cfg["action_dim"],
        action_horizon=cfg["head"]["horizon"],
        pytorch_compile_mode=None,
    )
    model = pi0_pytorch.PI0Pytorch(config).eval()
    size = cfg["vision"]["image_size"]

    def preprocess(observation, *, train=True):
        del train  # augmentations are the data pipeline's, and random
        obs = preprocessing.preprocess_observation_pytorch(
            observation, train=False, image_keys=tuple(cfg["image_keys"]), image_resolution=(size, size)
        )
        return (list(obs.images.values()), list(obs.image_masks.values()), obs.tokenized_prompt,
                obs.tokenized_prompt_mask, obs.state)  # fmt: skip

    model._preprocess_observation = preprocess  # noqa: SLF001
    return model


def fixture_inputs(cfg: dict, gen) -> dict:
    """The fixed inputs, drawn from gen in this order: pixels in [0, 1] per camera (images = pixels * 2 - 1, the
    model's range), image masks (sample 1 lacks its last camera), tokens padded with id 0 as tokenizers pad, with
    their mask, actions, the training noise and time, and the sampling noise."""
    import torch

    keys = cfg["image_keys"]
    b, size, horizon, adim = BATCH, cfg["vision"]["image_size"], cfg["head"]["horizon"], cfg["action_dim"]
    length, vocab = cfg["max_token_len"], cfg["llm"]["vocab_size"]
    pixels = {k: torch.rand(b, 3, size, size, generator=gen) for k in keys}
    image_masks = {k: torch.ones(b, dtype=torch.bool) for k in keys}
    image_masks[keys[-1]][1] = False
    valid = torch.tensor([length - 2, length // 2])
    token_mask = torch.arange(length)[None, :] < valid[:, None]
    return {
        "pixels": pixels,
        "images": {k: v * 2.0 - 1.0 for k, v in pixels.items()},
        "image_masks": image_masks,
        "tokens": torch.randint(1, vocab, (b, length), generator=gen) * token_mask,
        "token_mask": token_mask,
        "actions": torch.randn(b, horizon, adim, generator=gen),
        "noise": torch.randn(b, horizon, adim, generator=gen),
        "time": torch.tensor([0.3, 0.85]),
        "sample_noise": torch.randn(b, horizon, adim, generator=gen),
    }


def record_passes(model) -> tuple[list, list]:
    """Hooks on a PI0Pytorch / PI05Pytorch -> (velocities, prefills), lists that fill as the model runs: every
    output of action_out_proj, and the per-layer (keys, values) of every prefix-only pass of the joint model (the
    prefill of sample_actions), copied when made."""
    velocities, prefills = [], []
    model.action_out_proj.register_forward_hook(lambda mod, inp, output: velocities.append(output.detach().clone()))
    pwe = model.paligemma_with_expert
    joint_forward = pwe.forward

    def forward(*a, **kw):
        result = joint_forward(*a, **kw)
        if kw["inputs_embeds"][1] is None:
            prefills.append([(k.clone(), v.clone()) for k, v, *_ in result[1]])
        return result

    pwe.forward = forward
    return velocities, prefills


def golden_tensors(cfg: dict, inputs: dict, v_t, loss, sampled, velocities: list, prefills: list) -> dict:
    """The model-level golden: the inputs (not the pixels), the training forward's x_t (as openpi and LeRobot form
    it), velocity and loss, sample_actions with its per-step velocities and the prefix keys (after RoPE) / values
    of every layer from its one prefill."""
    import torch

    if len(velocities) != NUM_STEPS or len(prefills) != 1 or len(prefills[0]) != cfg["llm"]["depth"]:
        raise RuntimeError(f"expected {NUM_STEPS} denoising steps and 1 prefill of {cfg['llm']['depth']} layers: "
                           f"{len(velocities)}, {[len(p) for p in prefills]}")  # fmt: skip
    t, noise, actions = inputs["time"][:, None, None], inputs["noise"], inputs["actions"]
    golden = {f"images.{k}": v for k, v in inputs["images"].items()}
    golden |= {f"image_masks.{k}": v for k, v in inputs["image_masks"].items()}
    golden |= {k: inputs[k] for k in ("tokens", "token_mask", "actions", "noise", "time")}
    golden |= {
        "x_t": t * noise + (1 - t) * actions,
        "v_t": v_t,
        "loss": loss,
        "sample_noise": inputs["sample_noise"],
        "sample_actions": sampled,
        "sample_velocities": torch.stack(velocities, dim=1),  # "b step t a"
    }
    for i, (k, v) in enumerate(prefills[0]):
        golden[f"prefix_keys.{i}"], golden[f"prefix_values.{i}"] = k, v
    return golden


def save_golden(golden: dict, out: Path) -> None:
    import safetensors.torch

    safetensors.torch.save_file(
        {k: v.detach().contiguous() for k, v in golden.items()}, str(out / "golden.safetensors")
    )


def inner(args: argparse.Namespace) -> None:
    import types

    import safetensors.torch
    import torch
    import transformers

    torch.set_num_threads(1)
    out = Path(args.out)
    meta = sidevenv.read_meta(out)
    cfg = meta["config"]
    torch.manual_seed(SEED)
    model = build_openpi(cfg)
    gen = torch.Generator().manual_seed(SEED)
    randomize(model, gen)
    pg = model.paligemma_with_expert.paligemma
    if pg.lm_head.weight.data_ptr() != pg.model.language_model.embed_tokens.weight.data_ptr():
        raise RuntimeError("PaliGemma's lm_head is not tied to embed_tokens: the fixture would not be openpi's layout")

    x = fixture_inputs(cfg, gen)
    observation = types.SimpleNamespace(
        images=x["images"],
        image_masks=x["image_masks"],
        state=torch.zeros(BATCH, cfg["action_dim"]),
        tokenized_prompt=x["tokens"],
        tokenized_prompt_mask=x["token_mask"],
        token_ar_mask=None,
        token_loss_mask=None,
    )
    velocities, prefills = record_passes(model)
    with torch.no_grad():
        loss = model.forward(observation, x["actions"], noise=x["noise"], time=x["time"])
    (v_t,) = velocities
    velocities.clear()
    sampled = model.sample_actions("cpu", observation, noise=x["sample_noise"].clone(), num_steps=NUM_STEPS)
    golden = golden_tensors(cfg, x, v_t, loss, sampled, velocities, prefills)
    safetensors.torch.save_model(model, str(out / "model.safetensors"))
    save_golden(golden, out)
    sidevenv.write_meta(out, meta | {"transformers": transformers.__version__, "torch": torch.__version__})


def main() -> None:
    parser = sidevenv.arguments(__doc__, DEFAULT_VENV, DEFAULT_OUT)
    parser.add_argument("--openpi", default=DEFAULT_OPENPI, help="openpi checkout or bare git dir")
    args = parser.parse_args()
    (inner if args.inner else outer)(args)


if __name__ == "__main__":
    sys.exit(main())
