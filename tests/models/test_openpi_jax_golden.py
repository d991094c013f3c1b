"""Golden test: openpi JAX checkpoints (its pi0 / pi0.5 param tree, LoRA folded) load 1:1 into our pi05 / pi0 and
every ACoT preset, and our models compute what openpi's own JAX `Pi0` computes on them.

tests/fixtures/openpi_jax_{pi05,pi05_lora,pi0}_tiny/ were written by scripts/openpi_jax_golden.py: openpi's `Pi0`
(the openpi repo, not the ACoT fork) at a tiny geometry on seeded random weights, saved as an orbax checkpoint and
turned into params.safetensors by scripts/convert_jax_checkpoint.py, with openpi's outputs on fixed inputs (the
prefix K/V of every layer, the training forward's velocity and loss at the noise / time it drew, sample_actions with
fixed noise). The LoRA fixture has non-zero factors on every einsum and FeedForward of both stacks (VLM rank 4,
alpha 16; expert rank 8, alpha 32, rslora) and, as `folded.<name>`, the dense weight openpi's own LoRA modules
amount to (applied to identity inputs).
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from acot.config import PRESETS, make_config
from acot.models import ACoTPolicy
from acot.models.jax_lora import LORA_METADATA, fold_lora
from acot.models.weights import ACOT_ONLY, LoadReport, WeightsError, detect_layout, load_pretrained, read_source
from acot.types import ActionTargets, Observation
from tests.models.golden import TOL, assert_loads_every_tensor, assert_prefix_matches, config_with_overrides

FIXTURES = Path(__file__).parents[1] / "fixtures"
PI05, LORA, PI0 = (FIXTURES / f"openpi_jax_{name}_tiny" for name in ("pi05", "pi05_lora", "pi0"))
ACOT_PRESETS = [name for name in PRESETS if make_config(name).ear_expert or make_config(name).iar]


def meta(folder: Path) -> dict:
    return json.loads((folder / "meta.json").read_text())


def preset_of(folder: Path) -> str:
    return "pi0" if folder == PI0 else "pi05"


def fixture_policy(folder: Path) -> ACoTPolicy:
    m, preset = meta(folder), preset_of(folder)
    policy = ACoTPolicy(config_with_overrides(preset, m[f"overrides_of_make_config_{preset}_tiny"])).eval()
    assert json.loads(json.dumps(policy.cfg.to_dict())) == m["config"], "the tiny preset drifted from the fixture's"
    return policy


@pytest.fixture(scope="module", params=[PI05, LORA, PI0], ids=["pi05", "pi05_lora", "pi0"])
def loaded(request):
    torch.set_num_threads(1)
    folder = request.param
    policy = fixture_policy(folder)
    report = load_pretrained(policy, folder / "params.safetensors")
    return folder, load_file(str(folder / "golden.safetensors")), policy, report


def observation(golden: dict, policy: ACoTPolicy) -> Observation:
    keys = policy.cfg.image_keys
    return Observation(
        images={k: golden[f"images.{k}"] for k in keys},
        image_masks={k: golden[f"image_masks.{k}"] for k in keys},
        tokens=golden["tokens"],
        token_mask=golden["token_mask"],
        state=golden.get("state"),
    )


# ------------------------------------------------------------------------------------------------ pi05 / pi0
def test_every_tensor_loads_by_openpi_name(loaded):
    folder, _, policy, report = loaded
    assert_loads_every_tensor(report, policy, "openpi_jax")
    lora_names = {k for k in load_file(str(folder / "params.safetensors")) if "lora_" in k}
    assert bool(lora_names) == (folder == LORA)
    # Every LoRA'd dense weight, and only those, is listed as folded: 5 per stack (q, kv, attn_vec, gating, linear).
    assert len(report.folded) == len(lora_names) // 2 == (10 if folder == LORA else 0)


def test_prefix_cache_matches_openpi(loaded):
    _, golden, policy, _ = loaded
    with torch.no_grad():
        assert_prefix_matches(policy.backbone(observation(golden, policy)), golden)


def test_velocity_matches_openpi_training_forward(loaded):
    folder, golden, policy, _ = loaded
    obs = observation(golden, policy)
    with torch.no_grad():
        v = policy.head(golden["x_t"], golden["time"], policy.backbone(obs), state=obs.state)
    # pi0 feeds the float32 time features (angles up to ~1.5e3 rad, where an ulp is ~1e-4 rad; see
    # acot.models.flow.sincos_time_embedding) straight into action_time_mlp: measured 1.3e-5 at 1 of 160 elements.
    # Its loss and sampled actions match at 1e-5.
    torch.testing.assert_close(v, golden["v_t"], **(TOL if folder != PI0 else {"atol": 2e-5, "rtol": 1e-5}))
    if "v_t_folded" in golden:  # openpi itself with the LoRA folded in: the same to fp32 rounding (meta: ~1e-6)
        torch.testing.assert_close(v, golden["v_t_folded"], **TOL)
        assert meta(folder)["lora_fold_shift"] < 1e-5


def test_loss_matches_openpi(loaded):
    _, golden, policy, _ = loaded
    actions = golden["actions"]
    targets = ActionTargets(actions=actions, actions_valid=torch.ones(actions.shape[:2], dtype=torch.bool))
    with torch.no_grad():
        losses = policy.compute_loss(observation(golden, policy), targets, noise=golden["noise"], time=golden["time"])
    torch.testing.assert_close(losses["loss_head"], golden["loss"].mean(), **TOL)


def test_sample_actions_match_openpi(loaded):
    folder, golden, policy, _ = loaded
    with torch.no_grad():
        out = policy.sample_actions(
            observation(golden, policy), noise=golden["sample_noise"], num_steps=meta(folder)["num_steps"]
        )
    torch.testing.assert_close(out["actions"], golden["sample_actions"], **TOL)


def test_lora_folding_matches_openpi_modules():
    """Our fold of each factor pair against the dense weight openpi's Einsum / FeedForward amount to."""
    golden = load_file(str(LORA / "golden.safetensors"))
    report = LoadReport(str(LORA), "openpi_jax")
    folded = fold_lora(read_source(LORA / "params.safetensors"), report).tensors
    expected = {k.removeprefix("folded."): v for k, v in golden.items() if k.startswith("folded.")}
    assert sorted(expected) == sorted(report.folded) and len(expected) == 10
    assert not any("lora_" in k for k in folded)
    for name, value in expected.items():
        torch.testing.assert_close(folded[name], value, rtol=1e-6, atol=1e-6, msg=name)
    assert report.folded["PaliGemma/llm/layers/attn/q_einsum/w"] == "4 x lora_a lora_b (rank 4)"  # 16 / 4
    assert report.folded["PaliGemma/llm/layers/attn/q_einsum_1/w"].startswith("11.3137 x")  # rslora 32 / sqrt(8)
    assert report.folded["PaliGemma/llm/layers/mlp_1/linear"].startswith("1 x")  # openpi's FeedForward: unscaled


# ------------------------------------------------------------------------------------------------ ACoT presets
def acot_config(preset: str) -> object:
    """The ACoT preset at the pi0.5 fixture's geometry: the EAR's expert like the head's, the IAR at the VLM's."""
    overrides = dict(meta(PI05)["overrides_of_make_config_pi05_tiny"])
    base = make_config(preset)
    if base.ear_expert is not None:
        overrides["ear_expert"] = overrides["head_expert"]
    if base.iar is not None:
        llm = overrides["llm"]
        dim = llm["head_dim"] // 2 if base.iar.variant == "downsample" else llm["num_heads"] * llm["head_dim"]
        overrides["iar"] = dataclasses.asdict(base.iar) | {"dim": dim, "num_heads": llm["num_heads"]}
    return config_with_overrides(preset, overrides)


@pytest.fixture(scope="module")
def pi05_state():
    policy = fixture_policy(PI05)
    load_pretrained(policy, PI05 / "params.safetensors")
    return policy.state_dict()


@pytest.mark.parametrize("preset", ACOT_PRESETS)
def test_acot_presets_start_the_ear_and_the_head_from_the_action_expert(preset, pi05_state):
    policy = ACoTPolicy(acot_config(preset))
    report = load_pretrained(policy, PI05 / "params.safetensors")
    own = policy.state_dict()
    assert not report.missing and not report.mismatched and not report.unexpected
    fresh = sorted(name for name in own if name.startswith(ACOT_ONLY))
    assert sorted(report.initialized) == fresh and sorted(report.loaded + report.initialized) == sorted(own)
    ear = sorted(name for name in own if name.startswith("ear."))
    assert sorted(report.copied) == ear and bool(ear) == (policy.cfg.ear_expert is not None)
    for name in ear:  # the EAR's expert and projections are the pi0.5 head's, tensor for tensor
        torch.testing.assert_close(own[name], pi05_state["head." + name.removeprefix("ear.denoiser.")], rtol=0, atol=0)
    for name, value in pi05_state.items():  # the VLM and the head exactly as in pi05
        torch.testing.assert_close(own[name], value, rtol=0, atol=0, msg=name)


def test_acot_gets_the_folded_lora_weights_in_both_experts():
    policy = ACoTPolicy(acot_config("acot"))
    report = load_pretrained(policy, LORA / "params.safetensors")
    assert len(report.folded) == 10 and not report.missing and not report.unexpected
    reference = fixture_policy(LORA)
    load_pretrained(reference, LORA / "params.safetensors")
    own, theirs = policy.state_dict(), reference.state_dict()
    name = "expert.layers.2.self_attn.o_proj.weight"
    torch.testing.assert_close(own[f"ear.denoiser.{name}"], theirs[f"head.{name}"], rtol=0, atol=0)
    torch.testing.assert_close(own[f"head.{name}"], theirs[f"head.{name}"], rtol=0, atol=0)


def test_an_ear_of_another_width_is_an_error():
    cfg = acot_config("acot_ear")
    cfg = dataclasses.replace(cfg, ear_expert=dataclasses.replace(cfg.head_expert, width=24, mlp_dim=48))
    with pytest.raises(WeightsError, match="both start from the tree's one action expert"):
        load_pretrained(ACoTPolicy(cfg), PI05 / "params.safetensors")


def test_a_pi05_tree_in_pi0_names_what_is_missing():
    with pytest.raises(WeightsError, match=r"missing: state_proj/kernel \(for head\.state_proj\.weight"):
        load_pretrained(fixture_policy(PI0), PI05 / "params.safetensors")


# ------------------------------------------------------------------------------------------------ bad input
@pytest.fixture(scope="module")
def lora_tree():
    source = read_source(LORA / "params.safetensors")
    return source.tensors, source.metadata


def _write(tmp_path: Path, tensors: dict, metadata: dict | None) -> Path:
    file = tmp_path / "tree.safetensors"
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(file), metadata=metadata)
    return file


def _load(file: Path) -> ACoTPolicy:
    policy = fixture_policy(LORA)
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    try:
        load_pretrained(policy, file)
    finally:  # nothing written half: a failed load leaves the model as it was
        after = policy.state_dict()
        assert all(torch.equal(before[k], after[k]) for k in before)
    return policy


def test_an_unknown_name_is_an_error(lora_tree, tmp_path):
    tensors, metadata = lora_tree
    name = "PaliGemma/llm/layers/attn/q_einsum_2/w"  # an official ACoT name has no place in an openpi tree
    tensors = tensors | {"PaliGemma/llm/layers/attn/o_einsum/w": torch.zeros(2)}
    with pytest.raises(WeightsError, match="unknown names in the openpi_jax tree: PaliGemma/llm/layers/attn/o_einsum"):
        _load(_write(tmp_path, tensors, metadata))
    assert detect_layout([name]) == "official_acot"


def test_a_mis_shaped_tensor_is_an_error(lora_tree, tmp_path):
    tensors, metadata = lora_tree
    tensors = tensors | {"action_out_proj/kernel": torch.zeros(8, 16)}
    with pytest.raises(WeightsError, match=r"mismatched: action_out_proj/kernel: \(8, 16\) vs \(16, 8\)"):
        _load(_write(tmp_path, tensors, metadata))


def test_a_lora_factor_of_the_wrong_rank_is_an_error(lora_tree, tmp_path):
    tensors, metadata = lora_tree
    key = "PaliGemma/llm/layers/attn/kv_einsum/lora_b"  # rank 4: (4, 2, 1, 4, 16)
    with pytest.raises(WeightsError, match=rf"{key} has shape \(4, 2, 1, 3, 16\), but .*kv_einsum/w \(4, 2, 1, 32, "
                       r"16\) with rank 4 .* needs \(4, 2, 1, 4, 16\)"):  # fmt: skip
        _load(_write(tmp_path, tensors | {key: torch.zeros(4, 2, 1, 3, 16)}, metadata))
    both = {key: torch.zeros(4, 2, 1, 3, 16), key.replace("lora_b", "lora_a"): torch.zeros(4, 2, 1, 32, 3)}
    with pytest.raises(WeightsError, match=r"kv_einsum/lora_a has rank 3, but .* has rank 4"):
        _load(_write(tmp_path, tensors | both, metadata))


def test_lora_factors_need_their_partner_and_their_config(lora_tree, tmp_path):
    tensors, metadata = lora_tree
    key = "PaliGemma/llm/layers/mlp_1/linear_lora_b"
    with pytest.raises(WeightsError, match=r"linear_lora_a has no partner lora_b factor"):
        _load(_write(tmp_path, {k: v for k, v in tensors.items() if k != key}, metadata))
    with pytest.raises(WeightsError, match=r"no config \(alpha, rslora\) for the expert '_1'"):
        _load(_write(tmp_path, tensors, {LORA_METADATA: json.dumps({"": {"alpha": 16.0, "rslora": False}})}))
    with pytest.raises(WeightsError, match=f"metadata `{LORA_METADATA}` is not a JSON object"):
        _load(_write(tmp_path, tensors, {LORA_METADATA: "16"}))


def test_nnx_state_names_and_bfloat16_load(lora_tree, tmp_path):
    tensors, metadata = lora_tree
    file = _write(tmp_path, {f"{k}/value": v.to(torch.bfloat16) for k, v in tensors.items()}, metadata)
    policy = fixture_policy(LORA)
    report = load_pretrained(policy, file)
    assert len(report.folded) == 10 and not report.unexpected


def test_the_layouts_of_jax_trees():
    assert detect_layout(["PaliGemma/llm/layers/attn/q_einsum_1/w", "action_in_proj/kernel"]) == "openpi_jax"
    with pytest.raises(WeightsError, match="neither an official ACoT-VLA nor an openpi"):
        detect_layout(["params/dense/kernel"])


# ------------------------------------------------------------------------------------------------ regeneration
@pytest.mark.slow
def test_the_golden_script_reproduces_the_fixtures(tmp_path):
    """Reruns scripts/openpi_jax_golden.py (side venv, ~2 minutes) into tmp_path: the same params bit for bit, the
    same outputs to fp32 rounding (XLA's CPU code may differ by machine: a rerun of official_acot_golden.py here
    moved its outputs by up to 3e-6)."""
    script = Path(__file__).parents[2] / "scripts" / "openpi_jax_golden.py"
    subprocess.run([sys.executable, str(script), "--out", str(tmp_path)], check=True)
    for folder in (PI05, LORA, PI0):
        for name in ("params.safetensors", "golden.safetensors"):
            ours, theirs = load_file(str(folder / name)), load_file(str(tmp_path / folder.name / name))
            assert sorted(ours) == sorted(theirs)
            for key in ours:
                tol = {"rtol": 0, "atol": 0} if name == "params.safetensors" else TOL
                torch.testing.assert_close(theirs[key], ours[key], **tol, msg=f"{folder.name}/{name}: {key}")
