"""Regenerate tests/fixtures/official_acot_tiny/: what the official ACoT-VLA (JAX, flax nnx) computes on random weights.

Side venv: the first run creates one under ~/.cache/acot/official-acot-venv (override with --venv or
$ACOT_OFFICIAL_VENV): Python 3.11 with the official repo's pins where they install on this machine, CPU only:
jax / jaxlib 0.5.3, flax 0.10.2, jaxtyping 0.2.36, beartype 0.19.0, orbax-checkpoint 0.11.13, tensorstore 0.1.74,
ml_dtypes 0.4.1, numpy < 2, plus einops, typing_extensions, augmax, matplotlib (imported at the top of
model.py / nnx_utils.py) and safetensors. The official modules the model needs are extracted from --official (a
bare git dir or a checkout; default the local mirror) with `git archive`: src/openpi/models/{acot_vla, gemma,
siglip, lora, model, pi0}.py, src/openpi/shared/{array_typing, image_tools, nnx_utils}.py and
src/openpi/training/sharding.py. No shims: they import only the packages above. The script then re-runs itself
inside the side venv, where the official `ACOT_VLA` is built at the fixture geometry, and writes:

    params.safetensors   the official param tree flattened with "/"-joined names (openpi's JAX layout, e.g.
                         `PaliGemma/llm/layers/attn/q_einsum_1/w`; the scanned layers stay stacked)
    golden.safetensors   inputs and outputs: images (NCHW as acot takes them), masks, tokens, per-layer prefix K/V,
                         Z_im, the AGP output, the EAR / head velocities and the loss of compute_loss with the
                         noise / time it drew, sample_actions with the noises it drew
    meta.json            our ModelConfig dict, the overrides of make_config("acot", "tiny"), the official commit,
                         jax / flax versions

With --check-convert it also saves the params as an orbax checkpoint and checks that scripts/convert_jax_checkpoint.py
turns it back into the same tensors.

Run with the project's python:  .venv/bin/python scripts/official_acot_golden.py [--official PATH] [--venv DIR]

What is set around the official code (its model code runs unchanged):
  * `openpi.models.gemma.get_config` also knows the fixture's three Gemma variants (VLM, EAR `_1`, head `_2`),
    and `gemma.PALIGEMMA_VOCAB_SIZE` is the fixture's vocabulary (the Embedder reads it at setup).
  * `openpi.models.siglip.decode_variant` gives the fixture's SigLIP sizes for "So400m/14".
  * `openpi.models.model.IMAGE_RESOLUTION` is the fixture's (fake_obs, which initializes SigLIP's position
    embedding, reads it), and `preprocess_observation` gets the fixture's camera names and resolution: the official
    defaults are three cameras at 224 px.
  * compute_loss runs with train=False (the image augmentations are random data transforms, not the model).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import sidevenv  # noqa: E402  (the side venv, the extraction, meta.json and the re-run inside the venv)

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OFFICIAL = "/work/.mirror/AgibotTech+ACoT-VLA/repo"
DEFAULT_VENV = sidevenv.default_venv("ACOT_OFFICIAL_VENV", "official-acot-venv")
DEFAULT_OUT = ROOT / "tests" / "fixtures" / "official_acot_tiny"
# The official pyproject / uv overrides; all install as CPU wheels on Python 3.11.
PINS = {"jax": "0.5.3", "jaxlib": "0.5.3", "flax": "0.10.2", "jaxtyping": "0.2.36", "beartype": "0.19.0",
        "orbax-checkpoint": "0.11.13", "tensorstore": "0.1.74", "ml_dtypes": "0.4.1"}  # fmt: skip
EXTRA = ["numpy<2", "einops", "typing_extensions", "augmax", "matplotlib", "safetensors"]
OFFICIAL_FILES = [
    "src/openpi/__init__.py",
    "src/openpi/models/__init__.py",
    "src/openpi/models/acot_vla.py",
    "src/openpi/models/gemma.py",
    "src/openpi/models/lora.py",
    "src/openpi/models/model.py",
    "src/openpi/models/pi0.py",
    "src/openpi/models/siglip.py",
    "src/openpi/shared/__init__.py",
    "src/openpi/shared/array_typing.py",
    "src/openpi/shared/image_tools.py",
    "src/openpi/shared/nnx_utils.py",
    "src/openpi/training/sharding.py",
]
SEED = 0
NUM_STEPS = 10  # the official sample_actions uses one num_steps for both loops
BATCH = 2


# ------------------------------------------------------------------------------------------------ fixture config
def fixture_overrides() -> dict:
    """make_config("acot", "tiny") with these fields replaced (every field the official side is built from, so the
    fixture stays valid when the tiny preset changes). Small enough for a ~1 MB fp32 fixture; 6 VLM layers so that
    the official group_size of 3 gives two IAR projector groups; the EAR (24) and the head (16) differ in width so
    that mixing up the experts `_1` and `_2` cannot go unnoticed; 4 query heads over 1 KV head."""
    from acot.config import GemmaConfig, IARConfig, TrajectoryConfig, VisionConfig

    def expert(width: int) -> GemmaConfig:
        return GemmaConfig(width=width, depth=6, mlp_dim=2 * width, num_heads=4, num_kv_heads=1, head_dim=16)

    return {
        "image_keys": ("base_0_rgb", "wrist_0_rgb"),
        "action_dim": 8,
        "state_dim": 8,
        "time_conditioning": "adarms",
        "vision": VisionConfig(width=32, depth=2, mlp_dim=64, num_heads=2, patch_size=14, image_size=56),
        "llm": GemmaConfig(width=32, depth=6, mlp_dim=64, num_heads=4, num_kv_heads=1, head_dim=16, vocab_size=512),
        "ear_expert": expert(24),
        "head_expert": expert(16),
        "head": TrajectoryConfig(horizon=10, shift=1, num_steps=NUM_STEPS),
        "reference": TrajectoryConfig(horizon=15, shift=2, num_steps=NUM_STEPS),
        # The official DownsampleExtractor: d' = head_dim // 2, the VLM's heads, one query, groups of 3 layers.
        "iar": IARConfig("downsample", num_queries=1, dim=8, num_heads=4, share_every=3, masked=False),
        "agp": "official",
        "agp_num_heads": 4,
        "max_token_len": 12,
        "loss_weight_ref": 1.0,
        "loss_weight_head": 1.0,
    }


def fixture_config():
    import dataclasses

    from acot.config import make_config

    return dataclasses.replace(make_config("acot", "tiny"), **fixture_overrides())


# ------------------------------------------------------------------------------------------------ outer: setup
def extract_official(source: Path, dest_root: Path) -> tuple[Path, str]:
    """The official model modules from a bare git dir or a checkout -> (src dir for PYTHONPATH, commit)."""
    dest, commit = sidevenv.extract(source, dest_root, "official-acot", OFFICIAL_FILES, option="--official")
    return dest / "src", commit


def ensure_venv(venv: Path) -> Path:
    """-> the side venv's python, with the pinned JAX stack installed (by package name)."""
    check = ("import importlib.metadata as m, sys; pins = " + repr(PINS) + "; import einops, augmax, matplotlib, "
             "safetensors, typing_extensions; bad = {k: m.version(k) for k in pins if m.version(k) != pins[k]}; "
             "sys.exit(f'version mismatch: {bad}' if bad else 0)")  # fmt: skip
    return sidevenv.ensure_venv(venv, check, [*(f"{k}=={v}" for k, v in PINS.items()), *EXTRA])


def side_env(official_src: Path) -> dict:
    return dict(os.environ, PYTHONPATH=str(official_src), JAX_PLATFORMS="cpu")


def outer(args: argparse.Namespace) -> None:
    start = time.perf_counter()
    venv = Path(args.venv).expanduser()
    python = ensure_venv(venv)
    official_src, commit = extract_official(Path(args.official), venv.parent)
    meta = sidevenv.fixture_meta(
        "official ACoT-VLA ACOT_VLA (JAX, pi05=True, fp32) on seeded random weights, by "
        "scripts/official_acot_golden.py",
        fixture_config(), "acot", fixture_overrides(), official_commit=commit, num_steps=NUM_STEPS, seed=SEED,
        batch=BATCH,
    )  # fmt: skip
    out = Path(args.out)
    with tempfile.TemporaryDirectory() as tmp:
        orbax = ["--orbax", str(Path(tmp) / "params")] if args.check_convert else []
        sidevenv.run_inner(python, __file__, out, meta, side_env(official_src), *orbax)
        if args.check_convert:
            converted = Path(tmp) / "converted.safetensors"
            subprocess.run([str(python), str(Path(__file__).with_name("convert_jax_checkpoint.py")),
                            str(Path(tmp) / "params"), str(converted), "--inner"], check=True,
                           env=side_env(official_src))  # fmt: skip
            check_same_tensors(out / "params.safetensors", converted)
    sidevenv.report(out, start)


def check_same_tensors(a: Path, b: Path) -> None:
    from safetensors.numpy import load_file

    ta, tb = load_file(str(a)), load_file(str(b))
    if set(ta) != set(tb):
        raise SystemExit(f"convert check: names differ: {sorted(set(ta) ^ set(tb))[:8]}")
    bad = [k for k in ta if ta[k].shape != tb[k].shape or (ta[k] != tb[k]).any()]
    if bad:
        raise SystemExit(f"convert check: tensors differ: {bad[:8]}")
    print(f"convert check: the orbax round trip gives the same {len(ta)} tensors")


# ------------------------------------------------------------------------------------------------ inner: official
GEMMA_KEYS = ("width", "depth", "mlp_dim", "num_heads", "num_kv_heads", "head_dim")


def patch_geometry(cfg: dict, variants: dict, gemma, siglip, model) -> None:
    """Point an openpi-style tree's module-level sizes at the fixture's: the Gemma VARIANTS by name, the vocabulary,
    SigLIP's So400m/14 as the fixture's vision tower, and the image resolution and keys of preprocessing (shared
    by this script and scripts/openpi_jax_golden.py; the modules are the side venv's openpi ones)."""
    import functools

    real_get_config = gemma.get_config
    gemma.get_config = lambda variant: variants[variant] if variant in variants else real_get_config(variant)
    gemma.PALIGEMMA_VOCAB_SIZE = cfg["llm"]["vocab_size"]
    v = cfg["vision"]
    real_decode = siglip.decode_variant

    def decode_variant(variant):
        if variant != "So400m/14":
            return real_decode(variant)
        return {"width": v["width"], "depth": v["depth"], "mlp_dim": v["mlp_dim"], "num_heads": v["num_heads"],
                "patch_size": (v["patch_size"], v["patch_size"])}  # fmt: skip

    siglip.decode_variant = decode_variant
    size = (v["image_size"], v["image_size"])
    model.IMAGE_RESOLUTION = size
    model.preprocess_observation = functools.partial(
        model.preprocess_observation, image_keys=tuple(cfg["image_keys"]), image_resolution=size
    )


def patch_official(cfg: dict):
    """Point the official module-level sizes at the fixture; -> (acot_vla module, ACOTConfig kwargs)."""

    import openpi.models.acot_vla as acot_vla
    import openpi.models.gemma as gemma
    import openpi.models.model as model
    import openpi.models.siglip as siglip

    keys = GEMMA_KEYS
    variants = {name: gemma.Config(**{k: cfg[part][k] for k in keys})
                for name, part in (("fixture_llm", "llm"), ("fixture_ear", "ear_expert"),
                                   ("fixture_head", "head_expert"))}  # fmt: skip
    patch_geometry(cfg, variants, gemma, siglip, model)
    iar = cfg["iar"]
    if not (iar["variant"] == "downsample" and iar["share_every"] == 3 and iar["num_queries"] == 1
            and iar["dim"] == cfg["llm"]["head_dim"] // 2 and iar["num_heads"] == cfg["llm"]["num_heads"]):  # fmt: skip
        raise SystemExit(f"the fixture's IAR {iar} is not the official DownsampleExtractor's geometry")
    if cfg["agp"] != "official" or cfg["agp_num_heads"] != 4:
        raise SystemExit("the official AGP is 'official' with 4 heads")
    kwargs = dict(
        dtype="float32",
        paligemma_variant="fixture_llm",
        coarse_action_expert_variant="fixture_ear",
        action_expert_variant="fixture_head",
        action_dim=cfg["action_dim"],
        coarse_action_horizon=cfg["reference"]["horizon"],
        action_horizon=cfg["head"]["horizon"],
        max_token_len=cfg["max_token_len"],
        pi05=True,
        discrete_state_input=True,  # pi0.5: the state is prompt text; the model never reads observation.state
        adopt_explicit_action_reasoner=True,
        adopt_implicit_action_reasoner=True,
        downsample_based_implicit_extractor=True,
    )
    return acot_vla, kwargs


def flat_name(path) -> str:
    return "/".join(str(getattr(p, "key", p)) for p in path)


def fan_in(name: str, shape: tuple[int, ...]) -> int:
    """Input width of a kernel in the official layout (stacked layers lead where scanned)."""
    if name.endswith("attn_vec_einsum/w") or "attn_vec_einsum_" in name:
        return shape[-3] * shape[-2]  # (.., N, H, D)
    if name.endswith("/out/kernel"):  # flax / nnx attention output: (.., heads, hd, out)
        return shape[-3] * shape[-2]
    if name.endswith(("query/kernel", "key/kernel", "value/kernel")):
        return shape[-3]  # (.., in, heads, hd)
    if name == "PaliGemma/img/embedding/kernel":
        return shape[0] * shape[1] * shape[2]  # conv (ph, pw, cin, cout)
    return shape[-2]  # einsums (.., D, H) / (.., D, F), gemma linear (.., F, D), Dense / nnx.Linear (.., in, out)


def random_value(name: str, shape: tuple[int, ...], rng):
    """Non-trivial values everywhere: no norm is identity, no adaRMS Dense is zero, no bias is zero."""
    import numpy as np

    noise = rng.standard_normal(shape)
    if "/query_params/" in name:
        value = noise  # the official init: jax.random.normal
    elif name.endswith("input_embedding"):
        value = noise / np.sqrt(shape[-1])
    elif name.endswith("pos_embedding"):
        value = 0.5 * noise
    elif "norm" in name and "/Dense_0/" in name:  # adaRMS (scale, shift, gate) from the time embedding
        value = noise * 0.5 / np.sqrt(shape[-2]) if name.endswith("kernel") else 0.3 * noise
    elif name.endswith("/scale"):
        value = 1.0 + 0.2 * noise if name.startswith("PaliGemma/img/") else 0.2 * noise  # LayerNorm vs 1 + scale
    elif name.endswith("/bias"):
        value = 0.1 * noise
    elif name.endswith(("/kernel", "/w", "gating_einsum", "/linear")):
        value = noise / np.sqrt(fan_in(name, shape))
    else:
        raise SystemExit(f"randomize: no rule for {name} {shape}")
    return value.astype(np.float32)


def randomize(model, seed: int) -> dict:
    """Every Param of the official model drawn from numpy (by sorted name); -> the flat {name: array}."""
    import jax
    import numpy as np
    from flax import nnx

    rng = np.random.default_rng(seed)
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    leaves = jax.tree_util.tree_flatten_with_path(params.to_pure_dict())[0]
    flat = {flat_name(path): leaf for path, leaf in leaves}
    new = {name: random_value(name, tuple(flat[name].shape), rng) for name in sorted(flat)}
    if any(new[k].dtype != flat[k].dtype for k in flat):
        raise SystemExit("the official params are not all float32")
    pure = params.to_pure_dict()
    pure = jax.tree_util.tree_map_with_path(lambda path, _: new[flat_name(path)], pure)
    params.replace_by_pure_dict(pure)
    nnx.update(model, params)
    return new


def inner(args: argparse.Namespace) -> None:
    import einops
    import flax
    import jax
    import jax.numpy as jnp
    import numpy as np
    import openpi.models.model as _model
    from flax import nnx
    from openpi.models.pi0 import make_attn_mask
    from safetensors.numpy import save_file

    out = Path(args.out)
    meta = sidevenv.read_meta(out)
    cfg = meta["config"]
    acot_vla, kwargs = patch_official(cfg)
    config = acot_vla.ACOTConfig(**kwargs)
    model = config.create(jax.random.key(SEED))
    flat = randomize(model, SEED)

    # ---------------------------------------------------------------- inputs
    rng = np.random.default_rng(SEED + 1)
    b, size, adim = BATCH, cfg["vision"]["image_size"], cfg["action_dim"]
    length, vocab = cfg["max_token_len"], cfg["llm"]["vocab_size"]
    horizon, ref_horizon = cfg["head"]["horizon"], cfg["reference"]["horizon"]
    keys = list(cfg["image_keys"])
    images = {k: rng.uniform(-1, 1, (b, size, size, 3)).astype(np.float32) for k in keys}  # NHWC, as the official
    image_masks = {k: np.ones(b, dtype=bool) for k in keys}
    image_masks[keys[-1]][1] = False  # sample 1 lacks its last camera
    valid = np.array([length - 2, length // 2])
    token_mask = np.arange(length)[None, :] < valid[:, None]
    tokens = (rng.integers(1, vocab, (b, length)) * token_mask).astype(np.int32)  # padding id 0
    actions = rng.standard_normal((b, horizon, adim)).astype(np.float32)
    coarse_actions = rng.standard_normal((b, ref_horizon, adim)).astype(np.float32)
    obs = _model.Observation(
        images={k: jnp.asarray(v) for k, v in images.items()},
        image_masks={k: jnp.asarray(v) for k, v in image_masks.items()},
        state=jnp.zeros((b, adim), jnp.float32),
        tokenized_prompt=jnp.asarray(tokens),
        tokenized_prompt_mask=jnp.asarray(token_mask),
    )

    # ---------------------------------------------------------------- compute_loss, and what it drew
    loss_rng = jax.random.key(SEED + 2)
    _, time_rng, coarse_noise_rng, expert_noise_rng = jax.random.split(loss_rng, 4)  # as compute_loss splits
    coarse_noise = jax.random.normal(coarse_noise_rng, coarse_actions.shape)
    expert_noise = jax.random.normal(expert_noise_rng, actions.shape)
    t = jax.random.beta(time_rng, 1.5, 1, (b,)) * 0.999 + 0.001
    recorded = {}
    real_linear = nnx.Linear.__call__

    def recording_linear(self, x):
        y = real_linear(self, x)
        for name in ("coarse_action_out_proj", "action_out_proj"):
            if self is getattr(model, name):
                recorded.setdefault(name, []).append(np.asarray(y))
        return y

    nnx.Linear.__call__ = recording_linear
    try:
        loss = model.compute_loss(loss_rng, obs, jnp.asarray(actions), jnp.asarray(coarse_actions), train=False)
    finally:
        nnx.Linear.__call__ = real_linear
    if [len(recorded.get(n, [])) for n in ("coarse_action_out_proj", "action_out_proj")] != [1, 1]:
        raise SystemExit(f"expected one EAR and one head output projection in compute_loss: {recorded.keys()}")
    v_ref = recorded["coarse_action_out_proj"][0][:, -ref_horizon:]
    v_head = recorded["action_out_proj"][0][:, -horizon:]
    te = np.asarray(t)[:, None, None]
    loss_ref = np.mean(np.square((np.asarray(coarse_noise) - coarse_actions) - v_ref))
    loss_head = np.mean(np.square((np.asarray(expert_noise) - actions) - v_head))
    if not np.isclose(loss_ref + loss_head, float(loss), rtol=1e-6, atol=1e-7):
        raise SystemExit(f"re-derived noise / time do not reproduce the loss: {loss_ref + loss_head} vs {loss}")

    # ---------------------------------------------------------------- stage by stage, as compute_loss runs them
    pobs = _model.preprocess_observation(None, obs, train=False)
    prefix_tokens, prefix_mask, prefix_ar_mask = model.embed_prefix(pobs)
    positions = jnp.cumsum(prefix_mask, axis=1) - 1
    _, (k_all, v_all) = model.PaliGemma.llm(
        [prefix_tokens, None, None], mask=make_attn_mask(prefix_mask, prefix_ar_mask), positions=positions
    )
    z_im = model.implicit_action_reasoner(
        einops.rearrange(k_all, "L B T 1 D -> B L T D"), einops.rearrange(v_all, "L B T 1 D -> B L T D")
    )
    x_ref_t = te * np.asarray(coarse_noise) + (1 - te) * coarse_actions
    x_t = te * np.asarray(expert_noise) + (1 - te) * actions
    agp_tokens, _, _, _ = model.embed_suffix(
        pobs, jnp.asarray(x_t), t, explicit_action_reason=jnp.asarray(coarse_actions),
        implicit_action_reason=z_im, suf_type="expert",
    )  # fmt: skip

    # ---------------------------------------------------------------- sample_actions, and the noises it drew
    sample_rng = jax.random.key(SEED + 3)
    ref_rng, expert_rng = jax.random.split(sample_rng, 2)  # as sample_actions splits
    sample_ref_noise = jax.random.normal(ref_rng, (b, ref_horizon, adim))
    sample_noise = jax.random.normal(expert_rng, (b, horizon, adim))
    sampled = model.sample_actions(sample_rng, obs, num_steps=NUM_STEPS)

    golden = {f"images.{k}": v.transpose(0, 3, 1, 2) for k, v in images.items()}  # acot takes "b c h w"
    golden |= {f"image_masks.{k}": v for k, v in image_masks.items()}
    golden |= {
        "tokens": tokens.astype(np.int64),
        "token_mask": token_mask,
        "actions": actions,
        "coarse_actions": coarse_actions,
        "loss_ref_noise": coarse_noise,
        "loss_head_noise": expert_noise,
        "time": t,
        "x_ref_t": x_ref_t,
        "x_t": x_t,
        "v_ref": v_ref,
        "v_head": v_head,
        "loss": loss,
        "loss_ref": loss_ref,
        "loss_head": loss_head,
        "z_im": z_im,
        "agp_out": agp_tokens,
        "sample_ref_noise": sample_ref_noise,
        "sample_noise": sample_noise,
        "sample_actions": sampled["actions"],
        "sample_coarse_actions": sampled["coarse_actions"],
    }
    for i in range(k_all.shape[0]):  # "L B T K H" -> per layer "b k p e", as acot's PrefixCache
        golden[f"prefix_keys.{i}"] = np.asarray(k_all[i]).transpose(0, 2, 1, 3)
        golden[f"prefix_values.{i}"] = np.asarray(v_all[i]).transpose(0, 2, 1, 3)
    golden = {k: np.array(v, order="C") for k, v in golden.items()}  # (ascontiguousarray makes a 0-d loss 1-d)
    save_file({k: np.array(v, order="C") for k, v in flat.items()}, str(out / "params.safetensors"),
              metadata={"format": "official ACoT-VLA params, '/'-joined flax paths"})  # fmt: skip
    save_file(golden, str(out / "golden.safetensors"))
    sidevenv.write_meta(out, meta | {"jax": jax.__version__, "flax": flax.__version__, "numpy": np.__version__})
    if args.orbax:
        save_orbax(flat, Path(args.orbax))


def save_orbax(flat: dict, path: Path) -> None:
    """The params as an orbax PyTree checkpoint with a top-level "params" item, as openpi's restore_params reads."""
    import orbax.checkpoint as ocp
    from flax import traverse_util

    tree = traverse_util.unflatten_dict({tuple(k.split("/")): v for k, v in flat.items()})
    with ocp.PyTreeCheckpointer() as ckptr:
        ckptr.save(path.resolve(), {"params": tree})


def main() -> None:
    parser = sidevenv.arguments(__doc__, DEFAULT_VENV, DEFAULT_OUT)
    parser.add_argument("--official", default=DEFAULT_OFFICIAL, help="official ACoT-VLA checkout or bare git dir")
    parser.add_argument("--check-convert", action="store_true", help="also round-trip the params through orbax and "
                        "scripts/convert_jax_checkpoint.py")  # fmt: skip
    parser.add_argument("--orbax", default="", help=argparse.SUPPRESS)
    args = parser.parse_args()
    (inner if args.inner else outer)(args)


if __name__ == "__main__":
    sys.exit(main())
