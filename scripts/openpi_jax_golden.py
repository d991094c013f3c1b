"""Regenerate tests/fixtures/openpi_jax_{pi05,pi05_lora,pi0}_tiny/: openpi's own JAX pi0.5 / pi0 on random weights.

Side venv: the one of scripts/official_acot_golden.py (~/.cache/acot/official-acot-venv, override with --venv or
$ACOT_OFFICIAL_VENV; jax 0.5.3, flax 0.10.2, orbax-checkpoint 0.11.13, ... the pins openpi's pyproject shares with
the official fork) plus torch 2.13.0 CPU, which openpi's array_typing / image_tools / model.py import. openpi's JAX
model modules are extracted from --openpi (a bare git dir or a checkout; default the local mirror) with `git
archive`: src/openpi/models/{gemma, lora, model, pi0, pi0_config, siglip}.py, src/openpi/shared/{array_typing,
image_tools, nnx_utils}.py and src/openpi/training/sharding.py. One shim: `openpi.models_pytorch.pi0_pytorch`
(model.py imports it for `load_pytorch` only; the JAX model never reads it). The script re-runs itself inside the
side venv, where openpi's `Pi0` (pi05=True; pi05=False for the pi0 fixture) is built at the fixture geometry, and
writes, per fixture:

    params.safetensors   the param tree as scripts/convert_jax_checkpoint.py writes it: the inner run saves the
                         params as an orbax checkpoint, the converter restores it with openpi's restore_params
                         (and must give back the same tensors); LoRA factors stay, their alpha in the metadata
    golden.safetensors   inputs and outputs: images (NCHW as acot takes them), masks, tokens, per-layer prefix K/V,
                         the velocity and per-element loss of compute_loss with the noise / time it drew,
                         sample_actions with fixed noise; with LoRA also `folded.<name>`, the dense weight that
                         gives openpi's einsum / FeedForward output with its LoRA (openpi's own modules applied to
                         identity inputs, layer by layer)
    meta.json            our ModelConfig dict, the overrides of make_config("pi05" or "pi0", "tiny"), the LoRA configs,
                         the openpi commit, jax / flax versions

The LoRA fixture gives the VLM gemma_2b_lora's alpha (16) at rank 4 and the expert gemma_300m_lora's (32) at rank
8 with rslora, so both scalings differ from 1 and from each other; both factors are seeded random.

Run with the project's python:  .venv/bin/python scripts/openpi_jax_golden.py [--openpi PATH] [--venv DIR]

What is set around openpi's code (its model code runs unchanged): `gemma.get_config` also knows the fixture's two
Gemma variants and `gemma.PALIGEMMA_VOCAB_SIZE` is the fixture's vocabulary; `siglip.decode_variant` gives the
fixture's SigLIP for "So400m/14"; `model.IMAGE_RESOLUTION` and `preprocess_observation`'s camera names and
resolution are the fixture's; compute_loss runs with train=False (the augmentations are data transforms).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import official_acot_golden as official  # noqa: E402  (the side venv's pins, random values, the convert check)
import sidevenv  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OPENPI = "/work/.mirror/Physical-Intelligence+openpi/repo"
FIXTURES = {"plain": ROOT / "tests" / "fixtures" / "openpi_jax_pi05_tiny",
            "lora": ROOT / "tests" / "fixtures" / "openpi_jax_pi05_lora_tiny",
            "pi0": ROOT / "tests" / "fixtures" / "openpi_jax_pi0_tiny"}  # fmt: skip
PRESETS = {"plain": "pi05", "lora": "pi05", "pi0": "pi0"}
OPENPI_FILES = [
    "src/openpi/__init__.py",
    "src/openpi/models/__init__.py",
    "src/openpi/models/gemma.py",
    "src/openpi/models/lora.py",
    "src/openpi/models/model.py",
    "src/openpi/models/pi0.py",
    "src/openpi/models/pi0_config.py",
    "src/openpi/models/siglip.py",
    "src/openpi/shared/__init__.py",
    "src/openpi/shared/array_typing.py",
    "src/openpi/shared/image_tools.py",
    "src/openpi/shared/nnx_utils.py",
    "src/openpi/training/sharding.py",
]
SHIM_PI0_PYTORCH = '''"""Shim written by acot's scripts/openpi_jax_golden.py: openpi.models.model imports it for
load_pytorch only; the JAX model never reads it."""
'''
TORCH = "torch==2.13.0"
# {suffix: (rank, alpha, rslora)} of the attention and the FeedForward LoRA: "" the VLM, "_1" the action expert.
LORA = {"": (4, 16.0, False), "_1": (8, 32.0, True)}
SEED = 0
NUM_STEPS = 10
BATCH = 2


def fixture_overrides(preset: str = "pi05") -> dict:
    """make_config(preset, "tiny") with these fields replaced (every field openpi's side is built from). Both
    stacks 4 layers deep (openpi's mixture needs one depth) with 4 query heads over 1 KV head of 16."""
    from acot.config import GemmaConfig, TrajectoryConfig, VisionConfig

    return {
        "image_keys": ("base_0_rgb", "wrist_0_rgb"),
        "action_dim": 8,
        "state_dim": 8,
        "time_conditioning": "adarms" if preset == "pi05" else "concat",
        "vision": VisionConfig(width=32, depth=2, mlp_dim=64, num_heads=2, patch_size=14, image_size=42),
        "llm": GemmaConfig(width=32, depth=4, mlp_dim=64, num_heads=4, num_kv_heads=1, head_dim=16, vocab_size=256),
        "head_expert": GemmaConfig(width=16, depth=4, mlp_dim=32, num_heads=4, num_kv_heads=1, head_dim=16),
        "head": TrajectoryConfig(horizon=10, shift=1, num_steps=NUM_STEPS),
        "max_token_len": 12,
    }


def fixture_config(preset: str = "pi05"):
    import dataclasses

    from acot.config import make_config

    return dataclasses.replace(make_config(preset, "tiny"), **fixture_overrides(preset))


# ------------------------------------------------------------------------------------------------ outer
def extract_openpi(source: Path, dest_root: Path) -> tuple[Path, str]:
    dest, commit = sidevenv.extract(source, dest_root, "openpi-jax", OPENPI_FILES, option="--openpi")
    shim = dest / "src" / "openpi" / "models_pytorch" / "pi0_pytorch.py"
    shim.parent.mkdir(parents=True, exist_ok=True)
    shim.write_text(SHIM_PI0_PYTORCH)
    return dest / "src", commit


def ensure_venv(venv: Path) -> Path:
    official.ensure_venv(venv)
    return sidevenv.ensure_venv(venv, "import torch", [TORCH, "numpy<2"])


def outer(args: argparse.Namespace) -> None:
    venv = Path(args.venv).expanduser()
    python = ensure_venv(venv)
    openpi_src, commit = extract_openpi(Path(args.openpi), venv.parent)
    env = official.side_env(openpi_src)
    converter = Path(__file__).with_name("convert_jax_checkpoint.py")
    for variant in args.variants:
        start = time.perf_counter()
        out = Path(args.out) / FIXTURES[variant].name if args.out else FIXTURES[variant]
        lora = {s: {"rank": r, "alpha": a, "rslora": rs} for s, (r, a, rs) in LORA.items()} if variant == "lora" else {}
        preset = PRESETS[variant]
        meta = sidevenv.fixture_meta(
            f"openpi Pi0 (JAX, pi05={preset == 'pi05'}, fp32{', LoRA' if lora else ''}) on seeded random weights, "
            "by scripts/openpi_jax_golden.py",
            fixture_config(preset), preset, fixture_overrides(preset), lora=lora, openpi_commit=commit,
            num_steps=NUM_STEPS, seed=SEED, batch=BATCH,
        )  # fmt: skip
        with tempfile.TemporaryDirectory() as tmp:
            sidevenv.run_inner(python, __file__, out, meta, env, "--orbax", str(Path(tmp) / "params"))
            flags = [f"--lora-alpha-llm={LORA[''][1]}", f"--lora-alpha-expert={LORA['_1'][1]}"]
            flags += ["--lora-rslora-expert"] if LORA["_1"][2] else []
            written = Path(tmp) / "params.safetensors"
            cmd = [str(python), str(converter), "--inner", str(Path(tmp) / "params"), str(written), *flags]
            subprocess.run(cmd, check=True, env=env)
            official.check_same_tensors(out / "params.safetensors", written)
            written.replace(out / "params.safetensors")  # the converter's file, with its metadata
        sidevenv.report(out, start)


# ------------------------------------------------------------------------------------------------ inner: openpi
def patch_openpi(cfg: dict, lora: dict):
    """Point openpi's module-level sizes at the fixture; -> Pi0Config kwargs."""
    import openpi.models.gemma as gemma
    import openpi.models.lora as lora_mod
    import openpi.models.model as model
    import openpi.models.siglip as siglip

    keys = official.GEMMA_KEYS

    def variant(part: str, suffix: str):
        configs = {}
        if suffix in lora:
            c = lora[suffix]
            configs = {"attn": lora_mod.LoRAConfig(rank=c["rank"], alpha=c["alpha"], rslora=c["rslora"]),
                       "ffn": lora_mod.LoRAConfig(rank=c["rank"], alpha=c["alpha"], rslora=c["rslora"])}  # fmt: skip
        return gemma.Config(**{k: cfg[part][k] for k in keys}, lora_configs=configs)

    variants = {"fixture_llm": variant("llm", ""), "fixture_expert": variant("head_expert", "_1")}
    official.patch_geometry(cfg, variants, gemma, siglip, model)
    return dict(dtype="float32", paligemma_variant="fixture_llm", action_expert_variant="fixture_expert",
                action_dim=cfg["action_dim"], action_horizon=cfg["head"]["horizon"],
                max_token_len=cfg["max_token_len"], pi05=cfg["time_conditioning"] == "adarms")  # fmt: skip


def random_value(name: str, shape: tuple[int, ...], rng, lora: dict):
    """official_acot_golden's values for the dense tree. LoRA factors: lora_b / (4 x the einsum's scaling), so that
    each LoRA product is about a quarter of its dense weight (a wrong scaling shows, activations stay moderate)."""
    import numpy as np

    if name.endswith(("lora_a", "lora_b")):
        value = rng.standard_normal(shape) / np.sqrt(shape[-2])
        if name.endswith("lora_b"):
            c = lora["_1" if "_1/" in name else ""]
            einsum = name.endswith("/lora_b")  # openpi scales the einsums' LoRA only
            scale = (c["alpha"] / (np.sqrt(c["rank"]) if c["rslora"] else c["rank"])) if einsum else 1.0
            value = value / (4.0 * scale)
        return value.astype(np.float32)
    return official.random_value(name, shape, rng)


def set_params(model, values: dict | None = None) -> dict:
    """Replace every Param of `model` by values[flat name] (if given); -> the model's flat {name: array} before."""
    import jax
    from flax import nnx

    _, params, _ = nnx.split(model, nnx.Param, ...)
    flat = {official.flat_name(p): leaf for p, leaf in jax.tree_util.tree_flatten_with_path(params.to_pure_dict())[0]}
    if values is not None:
        pure = jax.tree_util.tree_map_with_path(lambda path, _: values[official.flat_name(path)], params.to_pure_dict())
        params.replace_by_pure_dict(pure)
        nnx.update(model, params)
    return flat


def randomize(model, seed: int, lora: dict) -> dict:
    import numpy as np

    rng = np.random.default_rng(seed)
    flat = set_params(model)
    new = {name: random_value(name, tuple(flat[name].shape), rng, lora) for name in sorted(flat)}
    set_params(model, new)
    return new


def folded_weights(flat: dict, lora: dict) -> dict:
    """-> {"folded.<dense name>": the weight of each LoRA'd einsum / FeedForward matmul, from openpi's own modules
    run on identity inputs, layer by layer}."""
    import jax.numpy as jnp
    import numpy as np
    import openpi.models.lora as lora_mod

    eqns = {"q_einsum": "BTD,NDH->BTNH", "kv_einsum": "BSD,2KDH->2BSKH", "attn_vec_einsum": "BTNH,NHD->BTD"}
    out = {}
    for name in sorted(flat):
        if not name.endswith("/lora_a") and not name.endswith("_lora_a"):
            continue
        if name.endswith("/lora_a"):  # an attention einsum: .../<einsum><suffix>/lora_a
            base = name.removesuffix("/lora_a")
            einsum = base.rsplit("/", 1)[1]
            suffix = "_1" if einsum.endswith("_1") else ""
            einsum = einsum.removesuffix(suffix)
            rank, alpha, rslora = (lora[suffix][k] for k in ("rank", "alpha", "rslora"))
            config = lora_mod.LoRAConfig(rank=rank, alpha=alpha, rslora=rslora)
            w, a, b = flat[f"{base}/w"], flat[name], flat[f"{base}/lora_b"]
            layers = []
            for i in range(w.shape[0]):
                module = lora_mod.Einsum(shape=w.shape[1:], lora_config=config)
                variables = {"params": {"w": w[i], "lora_a": a[i], "lora_b": b[i]}}
                if einsum == "attn_vec_einsum":  # x "B T N H" = identity over (N H) -> "B T D" = rows of W
                    n, h, _ = w.shape[1:]
                    x = jnp.eye(n * h, dtype=jnp.float32).reshape(1, n * h, n, h)
                    y = module.apply(variables, eqns[einsum], x)[0]  # (N H, D)
                    layers.append(np.asarray(y).reshape(w.shape[1:]))
                else:  # x "B T D" = identity over D -> "... T ... H" with T = D
                    d = w.shape[-2]
                    y = np.asarray(module.apply(variables, eqns[einsum], jnp.eye(d, dtype=jnp.float32)[None]))
                    y = y[:, 0] if einsum == "kv_einsum" else y[0]  # q: (D, N, H); kv: (2, D, K, H)
                    layers.append(y.transpose(1, 0, 2) if einsum == "q_einsum" else y.transpose(0, 2, 1, 3))
            out[f"folded.{base}/w"] = np.stack(layers)
        else:  # the FeedForward: .../mlp<suffix>/{gating_einsum,linear}_lora_a
            base = name.removesuffix("_lora_a")
            w, a, b = flat[base], flat[name], flat[f"{base}_lora_b"]
            dot = lora_mod.FeedForward._dot  # noqa: SLF001  (uses no module state: x, w and the factors only)
            layers = []
            for i in range(w.shape[0]):
                if base.endswith("gating_einsum"):  # (2, D, F): both halves
                    eye = jnp.eye(w.shape[2], dtype=jnp.float32)
                    layers.append(np.stack([np.asarray(dot(None, eye, w[i][j], (a[i][j], b[i][j]))) for j in (0, 1)]))
                else:  # (F, D)
                    eye = jnp.eye(w.shape[1], dtype=jnp.float32)
                    layers.append(np.asarray(dot(None, eye, w[i], (a[i], b[i]))))
            out[f"folded.{base}"] = np.stack(layers)
    return out


def record_out_proj(model):
    """Patch nnx.Linear so that the outputs of model.action_out_proj are recorded; -> (list, undo)."""
    from flax import nnx

    recorded, real = [], nnx.Linear.__call__

    def call(self, x):
        y = real(self, x)
        if self is model.action_out_proj:
            recorded.append(y)
        return y

    nnx.Linear.__call__ = call
    return recorded, lambda: setattr(nnx.Linear, "__call__", real)


def inner(args: argparse.Namespace) -> None:
    import flax
    import jax
    import jax.numpy as jnp
    import numpy as np
    import openpi.models.model as _model
    import openpi.models.pi0_config as pi0_config
    from openpi.models.pi0 import make_attn_mask
    from safetensors.numpy import save_file

    out = Path(args.out)
    meta = sidevenv.read_meta(out)
    cfg, lora = meta["config"], meta["lora"]
    model = pi0_config.Pi0Config(**patch_openpi(cfg, lora)).create(jax.random.key(SEED))
    flat = randomize(model, SEED, lora)
    if lora and not any(k.endswith("lora_b") for k in flat):
        raise SystemExit("the LoRA variant built no LoRA factors")

    rng = np.random.default_rng(SEED + 1)
    b, size, adim = BATCH, cfg["vision"]["image_size"], cfg["action_dim"]
    length, vocab, horizon = cfg["max_token_len"], cfg["llm"]["vocab_size"], cfg["head"]["horizon"]
    keys = list(cfg["image_keys"])
    images = {k: rng.uniform(-1, 1, (b, size, size, 3)).astype(np.float32) for k in keys}  # NHWC, as openpi
    image_masks = {k: np.ones(b, dtype=bool) for k in keys}
    image_masks[keys[-1]][1] = False  # sample 1 lacks its last camera
    valid = np.array([length - 2, length // 2])
    token_mask = np.arange(length)[None, :] < valid[:, None]
    tokens = (rng.integers(1, vocab, (b, length)) * token_mask).astype(np.int32)
    actions = rng.standard_normal((b, horizon, adim)).astype(np.float32)
    pi05 = cfg["time_conditioning"] == "adarms"
    state = np.zeros((b, adim), np.float32) if pi05 else rng.standard_normal((b, adim)).astype(np.float32)
    obs = _model.Observation(
        images={k: jnp.asarray(v) for k, v in images.items()},
        image_masks={k: jnp.asarray(v) for k, v in image_masks.items()},
        state=jnp.asarray(state),  # pi0.5: the state is prompt text, the model never reads it
        tokenized_prompt=jnp.asarray(tokens),
        tokenized_prompt_mask=jnp.asarray(token_mask),
    )

    loss_rng = jax.random.key(SEED + 2)
    _, noise_rng, time_rng = jax.random.split(loss_rng, 3)  # as compute_loss splits
    noise = jax.random.normal(noise_rng, actions.shape)
    t = jax.random.beta(time_rng, 1.5, 1, (b,)) * 0.999 + 0.001

    def training_forward():
        recorded, undo = record_out_proj(model)
        try:
            loss = model.compute_loss(loss_rng, obs, jnp.asarray(actions), train=False)
        finally:
            undo()
        if len(recorded) != 1:
            raise SystemExit(f"expected one action_out_proj call in compute_loss, got {len(recorded)}")
        return np.asarray(recorded[0])[:, -horizon:], loss

    v_t, loss = training_forward()
    if not np.allclose(np.mean(np.square(v_t - (np.asarray(noise) - actions)), -1), loss, rtol=1e-6, atol=1e-7):
        raise SystemExit("re-derived noise / time do not reproduce compute_loss")
    te = np.asarray(t)[:, None, None]
    x_t = te * np.asarray(noise) + (1 - te) * actions

    pobs = _model.preprocess_observation(None, obs, train=False)
    prefix_tokens, prefix_mask, prefix_ar_mask = model.embed_prefix(pobs)
    positions = jnp.cumsum(prefix_mask, axis=1) - 1
    _, (k_all, v_all) = model.PaliGemma.llm(
        [prefix_tokens, None], mask=make_attn_mask(prefix_mask, prefix_ar_mask), positions=positions
    )
    sample_noise = rng.standard_normal((b, horizon, adim)).astype(np.float32)
    sampled = model.sample_actions(jax.random.key(SEED + 3), obs, num_steps=NUM_STEPS, noise=jnp.asarray(sample_noise))

    golden = {f"images.{k}": v.transpose(0, 3, 1, 2) for k, v in images.items()}  # acot takes "b c h w"
    golden |= {f"image_masks.{k}": v for k, v in image_masks.items()}
    golden |= {"tokens": tokens.astype(np.int64), "token_mask": token_mask, "actions": actions, "noise": noise,
               "time": t, "x_t": x_t, "v_t": v_t, "loss": loss, "sample_noise": sample_noise,
               "sample_actions": sampled} | ({} if pi05 else {"state": state})  # fmt: skip
    for i in range(k_all.shape[0]):  # "L B T K H" -> per layer "b k p e", as acot's PrefixCache
        golden[f"prefix_keys.{i}"] = np.asarray(k_all[i]).transpose(0, 2, 1, 3)
        golden[f"prefix_values.{i}"] = np.asarray(v_all[i]).transpose(0, 2, 1, 3)
    if lora:  # last: the model's weights change
        golden |= folded_weights(flat, lora)
        # openpi's own velocity with every LoRA folded into its dense weight (factors zero): the fp32 rounding that
        # folding alone moves it by (adding x a b to x w, or x (w + a b)), which no fold can avoid.
        values = dict(flat) | {k.removeprefix("folded."): v for k, v in golden.items() if k.startswith("folded.")}
        set_params(model, {k: np.zeros_like(v) if k.endswith("lora_b") else v for k, v in values.items()})
        golden["v_t_folded"] = training_forward()[0]
        meta["lora_fold_shift"] = float(np.abs(golden["v_t_folded"] - v_t).max())
    save_file({k: np.array(v, order="C") for k, v in golden.items()}, str(out / "golden.safetensors"))
    save_file({k: np.array(v, order="C") for k, v in flat.items()}, str(out / "params.safetensors"))
    official.save_orbax(flat, Path(args.orbax))
    sidevenv.write_meta(out, meta | {"jax": jax.__version__, "flax": flax.__version__, "numpy": np.__version__})


def main() -> None:
    parser = sidevenv.arguments(__doc__, official.DEFAULT_VENV, Path(""))
    parser.set_defaults(out="")  # default: each variant's folder under tests/fixtures
    parser.add_argument("--openpi", default=DEFAULT_OPENPI, help="openpi checkout or bare git dir")
    parser.add_argument("--variants", nargs="+", default=list(FIXTURES), choices=list(FIXTURES))
    parser.add_argument("--orbax", default="", help=argparse.SUPPRESS)
    args = parser.parse_args()
    (inner if args.inner else outer)(args)


if __name__ == "__main__":
    sys.exit(main())
