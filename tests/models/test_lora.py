"""LoRA with openpi's semantics (acot.models.lora): parity with openpi's own JAX LoRA forward on the committed fixture
tests/fixtures/openpi_jax_pi05_lora_tiny/ (scripts/openpi_jax_golden.py: VLM rank 4 alpha 16, expert rank 8 alpha 32
rslora, non-zero factors on every einsum and FeedForward), the merge, the freeze filter, configs and bad input."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch
from safetensors.torch import load_file

from acot.config import LORA_GEMMA_2B, LORA_GEMMA_300M, LoraConfig, ModelConfig, make_config, with_lora
from acot.models import ACoTPolicy
from acot.models.lora import LoraLinear, frozen_by_lora, merge_lora, merge_lora_state, trainable_names
from acot.models.weights import WeightsError, load_pretrained, read_source
from acot.types import Observation
from tests.models.golden import TOL, assert_loads_every_tensor, assert_prefix_matches
from tests.models.test_openpi_jax_golden import LORA, PI05, _write, fixture_policy, meta, observation

# The fixture's LoRA (its meta.json): the VLM's and the action expert's.
FIXTURE_LORA = {"lora_llm": LoraConfig(rank=4, alpha=16.0), "lora_experts": LoraConfig(rank=8, alpha=32.0, rslora=True)}
PROJECTIONS = ("self_attn.q_proj", "self_attn.k_proj", "self_attn.v_proj", "self_attn.o_proj", "mlp.gate_proj",
               "mlp.up_proj", "mlp.down_proj")  # fmt: skip


def lora_fixture_policy(**lora) -> ACoTPolicy:
    base = fixture_policy(LORA)
    return ACoTPolicy(dataclasses.replace(base.cfg, **(lora or FIXTURE_LORA))).eval()


@pytest.fixture(scope="module")
def unmerged():
    torch.set_num_threads(1)
    policy = lora_fixture_policy()
    report = load_pretrained(policy, LORA / "params.safetensors")
    return policy, report, load_file(str(LORA / "golden.safetensors"))


def test_the_fixture_is_what_these_configs_say():
    lora = meta(LORA)["lora"]
    for field, suffix in (("lora_llm", ""), ("lora_experts", "_1")):
        ours = FIXTURE_LORA[field]
        assert (lora[suffix]["rank"], lora[suffix]["alpha"], lora[suffix]["rslora"]) == (ours.rank, ours.alpha,
                                                                                        ours.rslora)  # fmt: skip


# ------------------------------------------------------------------------------------------------ parity
def test_the_factors_load_unmerged_into_every_projection(unmerged):
    policy, report, _ = unmerged
    assert_loads_every_tensor(report, policy, "openpi_jax")
    assert not report.folded  # nothing folded: every factor pair went into a LoRA layer
    layers = [f"backbone.paligemma.language_model.layers.{i}" for i in range(4)]
    layers += [f"head.expert.layers.{i}" for i in range(4)]
    want = {f"{layer}.{p}.lora_{ab}" for layer in layers for p in PROJECTIONS for ab in "ab"}
    assert {name for name in policy.state_dict() if "lora" in name} == want
    tree = read_source(LORA / "params.safetensors").tensors
    state = policy.state_dict()
    # openpi's stacked factors, sliced: layer 2's k and v halves of kv_einsum, its up half of gating_einsum.
    llm = "backbone.paligemma.language_model.layers.2"
    attn, mlp = "PaliGemma/llm/layers/attn", "PaliGemma/llm/layers/mlp"
    assert torch.equal(state[f"{llm}.self_attn.k_proj.lora_a"], tree[f"{attn}/kv_einsum/lora_a"][2, 0])
    assert torch.equal(state[f"{llm}.self_attn.v_proj.lora_b"], tree[f"{attn}/kv_einsum/lora_b"][2, 1])
    assert torch.equal(state["head.expert.layers.2.mlp.up_proj.lora_b"], tree[f"{mlp}_1/gating_einsum_lora_b"][2, 1])


def test_unmerged_lora_forward_matches_openpi(unmerged):
    policy, _, golden = unmerged
    obs = observation(golden, policy)
    with torch.no_grad():
        cache = policy.backbone(obs)
        assert_prefix_matches(cache, golden)
        v = policy.head(golden["x_t"], golden["time"], cache, state=obs.state)
        out = policy.sample_actions(obs, noise=golden["sample_noise"], num_steps=meta(LORA)["num_steps"])
    torch.testing.assert_close(v, golden["v_t"], **TOL)
    torch.testing.assert_close(out["actions"], golden["sample_actions"], **TOL)


def test_the_merge_is_openpis_folded_weights(unmerged):
    policy, _, _ = unmerged
    cfg, merged = merge_lora(policy)
    dense = fixture_policy(LORA)  # the importer folds the tree's LoRA into this one (checked against openpi's fold)
    load_pretrained(dense, LORA / "params.safetensors")
    assert cfg == dense.cfg and sorted(merged) == sorted(dense.state_dict())
    for name, value in dense.state_dict().items():
        torch.testing.assert_close(merged[name], value, rtol=1e-6, atol=1e-6, msg=name)


def test_merged_policy_samples_the_same_actions():
    """An ACoT model (EAR and head experts, IAR, AGP) with LoRA everywhere, factors large enough to matter."""
    cfg = with_lora(make_config("acot"), "llm,experts")
    cfg = dataclasses.replace(cfg, lora_llm=dataclasses.replace(cfg.lora_llm, init_std=0.1, rslora=True),
                              lora_experts=dataclasses.replace(cfg.lora_experts, init_std=0.1, alpha=64.0))  # fmt: skip
    policy = ACoTPolicy(cfg).eval()
    with torch.no_grad():  # open the experts' adaRMS gates (zero at init: every block would be the identity)
        for name, p in policy.named_parameters():
            if ".dense." in name:
                p.normal_(0, 0.05)
    dense_cfg, state = merge_lora(policy)
    assert dense_cfg == dataclasses.replace(cfg, lora_llm=None, lora_experts=None)
    dense = ACoTPolicy(dense_cfg).eval()
    dense.load_state_dict(state)  # strict: exactly the dense model's tensors
    assert not any(isinstance(m, LoraLinear) for m in dense.modules())
    b = 2
    obs = random_observation(cfg, b)
    noise = torch.randn(b, cfg.head.horizon, cfg.action_dim)
    ref_noise = torch.randn(b, cfg.reference.horizon, cfg.action_dim)
    with torch.no_grad():
        ours = policy.sample_actions(obs, noise=noise, ref_noise=ref_noise)
        theirs = dense.sample_actions(obs, noise=noise, ref_noise=ref_noise)
        base = ACoTPolicy(dense_cfg).eval()
        base.load_state_dict({k: v for k, v in policy.state_dict().items() if "lora_" not in k})
        without = base.sample_actions(obs, noise=noise, ref_noise=ref_noise)
    for key in ("actions", "coarse_actions"):
        torch.testing.assert_close(theirs[key], ours[key], **TOL)
        assert (without[key] - ours[key]).abs().max() > 1e-3  # the factors do change the actions


def random_observation(cfg: ModelConfig, b: int) -> Observation:
    size = cfg.vision.image_size
    tokens = torch.randint(0, cfg.llm.vocab_size, (b, cfg.max_token_len))
    mask = torch.arange(cfg.max_token_len)[None] < torch.tensor([[20], [9]])
    return Observation(images={k: torch.rand(b, 3, size, size) * 2 - 1 for k in cfg.image_keys},
                       image_masks={k: torch.ones(b, dtype=torch.bool) for k in cfg.image_keys},
                       tokens=tokens, token_mask=mask, state=None)  # fmt: skip


def test_merge_needs_lora_and_whole_pairs():
    cfg = with_lora(make_config("pi05"), "experts")
    state = ACoTPolicy(cfg).state_dict()
    with pytest.raises(ValueError, match="has no LoRA to merge"):
        merge_lora_state(make_config("pi05"), state)
    name = "head.expert.layers.1.mlp.down_proj.lora_b"
    with pytest.raises(ValueError, match=rf"no {name.replace('.', '[.]')} beside it"):
        merge_lora_state(cfg, {k: v for k, v in state.items() if k != name})
    with pytest.raises(ValueError, match="backbone.* a LoRA factor where the config has no LoRA"):
        merge_lora_state(cfg, state | {"backbone.paligemma.language_model.layers.0.mlp.up_proj.lora_a": torch.zeros(1)})


# ------------------------------------------------------------------------------------------------ layers, init
def test_openpi_init_and_scalings():
    cfg = with_lora(make_config("acot", "paper"), "llm,experts")
    assert (cfg.lora_llm, cfg.lora_experts) == (LORA_GEMMA_2B, LORA_GEMMA_300M) == (LoraConfig(16, 16.0),
                                                                                   LoraConfig(32, 32.0))  # fmt: skip
    policy = ACoTPolicy(with_lora(make_config("pi05"), "llm,experts", rank=64))
    mods = dict(policy.named_modules())
    q = mods["backbone.paligemma.language_model.layers.0.self_attn.q_proj"]
    assert isinstance(q, LoraLinear) and q.scale == 1.0  # rank override keeps alpha / rank
    for factor in (q.lora_a, q.lora_b):  # openpi: both factors normal(0.01), B not zero as in peft
        assert abs(factor.std().item() - 0.01) < 1e-3 and abs(factor.mean().item()) < 1e-3
    assert LoraConfig(8, 32.0, rslora=True).scaling == pytest.approx(32 / 8**0.5)
    ffn = ACoTPolicy(dataclasses.replace(policy.cfg, lora_experts=LoraConfig(8, 32.0)))
    mods = dict(ffn.named_modules())
    assert mods["head.expert.layers.0.self_attn.o_proj"].scale == 4.0
    assert mods["head.expert.layers.0.mlp.down_proj"].scale == 1.0  # openpi's FeedForward LoRA is unscaled


def test_a_model_without_lora_is_unchanged_and_lora_keeps_its_base_init():
    cfg = make_config("acot")
    torch.manual_seed(3)
    plain = ACoTPolicy(cfg).state_dict()
    torch.manual_seed(3)
    adapted = ACoTPolicy(with_lora(cfg, "llm,experts")).state_dict()
    assert not any("lora" in name for name in plain)
    assert sorted(plain) == sorted(k for k in adapted if "lora_" not in k)
    for name, value in plain.items():  # LoRA is added after every other module: the same base weights
        assert torch.equal(adapted[name], value), name


# ------------------------------------------------------------------------------------------------ freezing
def prefixes(names) -> set[str]:
    """A name's module path up to (and without) the layer index or the leaf."""
    out = set()
    for name in names:
        parts = name.split(".")
        cut = next((i for i, p in enumerate(parts) if p.isdigit()), len(parts) - 1)
        out.add(".".join(parts[:cut]))
    return out


def test_the_freeze_filter_of_openpis_low_memory_configs():
    policy = ACoTPolicy(with_lora(make_config("acot"), "llm,experts"))
    trainable = trainable_names(policy)
    tower = "backbone.paligemma.vision_tower"
    projections = ("action_in_proj", "action_out_proj", "time_mlp_in", "time_mlp_out")
    assert prefixes(n for n in trainable if "lora_" not in n) == {
        f"{tower}.embeddings.patch_embedding", f"{tower}.embeddings.position_embedding", f"{tower}.encoder.layers",
        f"{tower}.post_layernorm", "backbone.paligemma.multi_modal_projector.linear",
        *(f"{d}.{p}" for d in ("head", "ear.denoiser") for p in projections),
        "iar.query_params", "iar.q_proj", "iar.k_proj", "iar.v_proj", "iar.out_proj",
        *{n.rsplit(".", 1)[0] for n in trainable if n.startswith("agp.")},
    }  # fmt: skip
    assert not any(n.startswith("agp.") and "lora" in n for n in trainable)
    factors = {n for n, _ in policy.named_parameters() if "lora_" in n}
    last = "backbone.paligemma.language_model.layers.3."
    unused = {n for n in factors if n.startswith(last) and ("q_proj" in n or "o_proj" in n or ".mlp." in n)}
    assert len(unused) == 10 and factors - unused == {n for n in trainable if "lora_" in n}
    assert set(frozen_by_lora(policy)) == {n for n, _ in policy.named_parameters()
                                           if n.startswith(("backbone.paligemma.language_model.", "head.expert.",
                                                            "ear.denoiser.expert.")) and "lora_" not in n}  # fmt: skip


def test_lora_on_the_experts_only_leaves_the_llm_trainable_and_the_embedder_option():
    policy = ACoTPolicy(with_lora(make_config("pi05"), "experts"))
    trainable = set(trainable_names(policy))
    assert "backbone.paligemma.language_model.layers.0.self_attn.q_proj.weight" in trainable
    assert "head.expert.layers.0.self_attn.q_proj.weight" not in trainable
    assert "head.expert.layers.0.input_layernorm.dense.weight" not in trainable  # adaRMS of a LoRA'd stack
    embed = "backbone.paligemma.language_model.embed_tokens.weight"
    assert embed in trainable
    cfg = with_lora(make_config("pi05"), "llm")
    assert embed not in trainable_names(ACoTPolicy(cfg))
    assert embed in trainable_names(ACoTPolicy(dataclasses.replace(cfg, freeze_llm_embedder=False)))


# ------------------------------------------------------------------------------------------------ configs
def test_to_dict_round_trip_and_no_lora_keys_without_lora():
    plain = make_config("acot")
    assert not any(k.startswith("lora") for k in plain.to_dict())
    adapted = with_lora(plain, "llm,experts", rank=4)
    data = json.loads(json.dumps(adapted.to_dict()))
    assert data["lora_llm"] == {"rank": 4, "alpha": 4.0, "rslora": False, "init_std": 0.01}
    assert ModelConfig.from_dict(data) == adapted and ModelConfig.from_dict(plain.to_dict()) == plain
    with pytest.raises(ValueError, match="ModelConfig.lora_llm: unknown keys"):
        ModelConfig.from_dict(data | {"lora_llm": {"rank": 4, "alpa": 4.0}})


@pytest.mark.parametrize(("targets", "rank", "error"), [
    ("llm,vision", None, r"unknown \['vision'\]"),
    ("", None, "nothing to adapt"),
    (" , ", None, "nothing to adapt"),
    ("llm,llm", None, "named twice"),
    ("llm", 0, "rank 0 must be a positive integer"),
    ("experts", -2, "rank -2 must be a positive integer"),
    ("experts", True, "rank True must be a positive integer"),
])  # fmt: skip
def test_with_lora_rejects_bad_choices(targets, rank, error):
    with pytest.raises(ValueError, match=error):
        with_lora(make_config("pi05"), targets, rank)


def test_lora_config_validates():
    with pytest.raises(ValueError, match="LoraConfig.rank must be a positive integer"):
        LoraConfig(rank=0)
    with pytest.raises(ValueError, match="LoraConfig.alpha=0"):
        LoraConfig(alpha=0)


# ------------------------------------------------------------------------------------------------ import errors
def test_a_tree_without_lora_leaves_the_factors_at_their_init():
    policy = lora_fixture_policy()
    before = {k: v.clone() for k, v in policy.state_dict().items() if "lora_" in k}
    report = load_pretrained(policy, PI05 / "params.safetensors")
    assert sorted(report.initialized) == sorted(before) and not report.missing
    assert all(torch.equal(policy.state_dict()[k], v) for k, v in before.items())


def test_lora_on_one_stack_folds_the_other():
    policy = lora_fixture_policy(lora_experts=FIXTURE_LORA["lora_experts"])
    report = load_pretrained(policy, LORA / "params.safetensors")
    assert len(report.folded) == 5 and all("_1" not in name for name in report.folded)
    golden = load_file(str(LORA / "golden.safetensors"))
    obs = observation(golden, policy)
    with torch.no_grad():
        v = policy.head(golden["x_t"], golden["time"], policy.backbone(obs), state=obs.state)
    torch.testing.assert_close(v, golden["v_t"], **TOL)


def _unchanged_after(policy: ACoTPolicy, file) -> None:
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    try:
        load_pretrained(policy, file)
    finally:  # nothing written half: a failed load leaves the model as it was
        assert all(torch.equal(before[k], v) for k, v in policy.state_dict().items())


def test_a_rank_unlike_the_trees_is_an_error_naming_key_and_shapes():
    policy = lora_fixture_policy(lora_llm=LoraConfig(rank=8, alpha=16.0), lora_experts=FIXTURE_LORA["lora_experts"])
    with pytest.raises(WeightsError, match=r"PaliGemma/llm/layers/attn/q_einsum/lora_a: \(4, 4, 32, 4\) vs \(4, 4, 32, "
                       r"8\) \(for backbone.*q_proj.lora_a; LoRA rank 4 in the tree, 8 in the model\)"):  # fmt: skip
        _unchanged_after(policy, LORA / "params.safetensors")


def test_an_alpha_unlike_the_trees_is_an_error(tmp_path):
    policy = lora_fixture_policy(lora_llm=FIXTURE_LORA["lora_llm"], lora_experts=LoraConfig(rank=8, alpha=32.0))
    with pytest.raises(WeightsError, match=r"attn_vec_einsum_1/lora_a was trained with alpha 32, rslora True; the "
                       r"model's LoRA has alpha 32, rslora False"):  # fmt: skip
        _unchanged_after(policy, LORA / "params.safetensors")
    source = read_source(LORA / "params.safetensors")
    key = "PaliGemma/llm/layers/attn/q_einsum/lora_b"
    file = _write(tmp_path, {k: v for k, v in source.tensors.items() if k != key}, source.metadata)
    with pytest.raises(WeightsError, match=r"q_einsum/lora_a has no partner PaliGemma/llm/layers/attn/q_einsum/lora_b"):
        _unchanged_after(lora_fixture_policy(), file)
    with pytest.raises(WeightsError, match=r"no config \(alpha, rslora\) for the expert ''"):
        _unchanged_after(lora_fixture_policy(), _write(tmp_path, source.tensors, {}))


def test_an_official_acot_tree_into_a_lora_model_loads_with_fresh_factors():
    from tests.models.test_official_golden import FIXTURE, PARAMS, fixture_config

    cfg = with_lora(fixture_config(json.loads((FIXTURE / "meta.json").read_text())), "llm,experts", rank=2)
    policy = ACoTPolicy(cfg)
    report = load_pretrained(policy, PARAMS)
    factors = sorted(name for name in policy.state_dict() if "lora_" in name)
    assert len(factors) == 3 * cfg.llm.depth * 7 * 2 and not report.missing and not report.mismatched
    assert sorted(n for n in report.initialized if "lora_" in n) == factors
