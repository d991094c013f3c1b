"""Golden test: our `acot` preset computes what the official ACoT-VLA code (JAX, flax nnx) computes on the same weights.

tests/fixtures/official_acot_tiny/ was written by scripts/official_acot_golden.py: the official `ACOT_VLA` (pi05,
explicit + implicit reasoners, downsample extractor) built in a side venv at a tiny geometry with random weights,
its param tree flattened with "/" as `scripts/convert_jax_checkpoint.py` writes real checkpoints, and its outputs on
fixed inputs (two samples, one without its wrist camera, padded prompts): the prefix K/V of every layer, Z_im, the
AGP output, the EAR and head velocities and the loss of compute_loss at the noise / time it drew, and
sample_actions with the noises it drew. The weights go through our own loader (layout `official_acot`).

Time features: ours are float32 op by op as the official `posemb_sincos` (pi0.py); in float64 (openpi's PyTorch
port) the velocities moved by up to 5.9e-5 against this fixture, so the 1e-5 comparison here guards that choice.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from acot.models import ACoTPolicy
from acot.models.weights import WeightsError, detect_layout, load_pretrained
from acot.types import ActionTargets
from tests.models.golden import (
    TOL,
    assert_loads_every_tensor,
    assert_prefix_matches,
    config_with_overrides,
    load_fixture,
    observation,
    prefix_cache,
)

FIXTURE = Path(__file__).parents[1] / "fixtures" / "official_acot_tiny"
PARAMS = FIXTURE / "params.safetensors"


def fixture_config(meta: dict, preset: str = "acot"):
    """make_config(preset, "tiny") with the fixture's overrides (the fields the official side was built from)."""
    overrides = dict(meta["overrides_of_make_config_acot_tiny"])
    if preset == "acot_ear":
        overrides["iar"] = None
    if preset == "acot_iar":
        overrides["ear_expert"] = None
    return config_with_overrides(preset, overrides)


@pytest.fixture(scope="module")
def fixture():
    torch.set_num_threads(1)
    meta, golden, policy, report = load_fixture(FIXTURE, "acot", PARAMS)
    assert json.loads(json.dumps(policy.cfg.to_dict())) == meta["config"], (
        "the tiny preset drifted from the config the fixture was made for"
    )
    return meta, golden, policy, report, prefix_cache(policy, golden)


def guidance(policy: ACoTPolicy, golden: dict, cache):
    """Z_ex of the teacher-forced reference and Z_im, as the official compute_loss forms them."""
    return policy.ear.embed(golden["coarse_actions"]), policy.iar(cache)


# ------------------------------------------------------------------------------------------------ loading
def test_every_tensor_loads_by_official_name(fixture):
    _, _, policy, report, _ = fixture
    assert_loads_every_tensor(report, policy, "official_acot")


def test_stacked_and_reshaped_tensors_land_where_they_belong(fixture):
    _, _, policy, _, _ = fixture
    official, own = load_file(str(PARAMS)), policy.state_dict()
    q = official["PaliGemma/llm/layers/attn/q_einsum_1/w"]  # "L N D H": the EAR's layer 4, head 2
    ours = own["ear.denoiser.expert.layers.4.self_attn.q_proj.weight"].view(q.shape[1], q.shape[3], q.shape[2])
    torch.testing.assert_close(ours[2], q[4, 2].T, rtol=0, atol=0)
    kv = official["PaliGemma/llm/layers/attn/kv_einsum_2/w"]  # "L 2 K D H": the head's values of layer 5
    torch.testing.assert_close(own["head.expert.layers.5.self_attn.v_proj.weight"], kv[5, 1, 0].T, rtol=0, atol=0)
    torch.testing.assert_close(own["iar.q_proj.1.weight"], official["implicit_action_reasoner/q_proj/1/kernel"].T)
    attn_out = official["explicit_action_reasoner/attn/out/kernel"]  # "heads hd out"
    torch.testing.assert_close(
        own["agp.explicit_action_reasoner.attn.out.weight"], attn_out.flatten(0, 1).T, rtol=0, atol=0
    )


# ------------------------------------------------------------------------------------------------ stage by stage
def test_prefix_cache_matches_official(fixture):
    _, golden, _, _, cache = fixture
    assert_prefix_matches(cache, golden)


def test_implicit_reasoner_matches_official(fixture):
    _, golden, policy, _, cache = fixture
    with torch.no_grad():
        torch.testing.assert_close(policy.iar(cache), golden["z_im"], **TOL)


def test_agp_output_matches_official(fixture):
    _, golden, policy, _, cache = fixture
    with torch.no_grad():
        z_ex, z_im = guidance(policy, golden, cache)
        tokens = policy.agp(policy.head.action_in_proj(golden["x_t"]), z_ex=z_ex, z_im=z_im)
    torch.testing.assert_close(tokens, golden["agp_out"], **TOL)


def test_velocities_match_official(fixture):
    _, golden, policy, _, cache = fixture
    with torch.no_grad():
        v_ref = policy.ear.velocity(golden["x_ref_t"], golden["time"], cache)
        z_ex, z_im = guidance(policy, golden, cache)
        v = policy.head(golden["x_t"], golden["time"], cache, guide=policy._guide(z_ex, None, z_im, None))  # noqa: SLF001
    torch.testing.assert_close(v_ref, golden["v_ref"], **TOL, msg="EAR velocity")
    torch.testing.assert_close(v, golden["v_head"], **TOL, msg="head velocity")


def test_loss_matches_official(fixture):
    _, golden, policy, _, _ = fixture
    actions, reference = golden["actions"], golden["coarse_actions"]
    targets = ActionTargets(
        actions=actions,
        actions_valid=torch.ones(actions.shape[:2], dtype=torch.bool),
        reference=reference,
        reference_valid=torch.ones(reference.shape[:2], dtype=torch.bool),
    )
    with torch.no_grad():
        losses = policy.compute_loss(
            observation(policy.cfg, golden),
            targets,
            noise=golden["loss_head_noise"],
            ref_noise=golden["loss_ref_noise"],
            time=golden["time"],
        )
    # Averaged over 2 x 25 x 8 errors, the time-feature difference stays below 1e-5 here (measured 3.8e-6).
    for key in ("loss", "loss_ref", "loss_head"):
        torch.testing.assert_close(losses[key], golden[key], **TOL, msg=key)


def test_sample_actions_match_official(fixture):
    meta, golden, policy, _, _ = fixture
    out = policy.sample_actions(
        observation(policy.cfg, golden),
        noise=golden["sample_noise"],
        ref_noise=golden["sample_ref_noise"],
        num_steps=meta["num_steps"],
        ref_num_steps=meta["num_steps"],  # the official sample_actions runs both loops with one num_steps
    )
    torch.testing.assert_close(out["coarse_actions"], golden["sample_coarse_actions"], **TOL)
    torch.testing.assert_close(out["actions"], golden["sample_actions"], **TOL)


# ------------------------------------------------------------------------------------------------ importer errors
@pytest.fixture(scope="module")
def official_tensors():
    return load_file(str(PARAMS))


@pytest.fixture(scope="module")
def acot_model(fixture):
    return ACoTPolicy(fixture[2].cfg)


def _write(tmp_path, tensors: dict) -> Path:
    file = tmp_path / "official.safetensors"
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(file))
    return file


def test_an_unknown_official_name_is_an_error(official_tensors, acot_model, tmp_path):
    name = "PaliGemma/llm/layers/attn/o_einsum_1/w"
    file = _write(tmp_path, official_tensors | {name: torch.zeros(6, 4, 24, 2)})
    with pytest.raises(WeightsError, match=f"unknown names in the official_acot tree: {name}"):
        load_pretrained(acot_model, file)
    report = load_pretrained(acot_model, file, strict=False)  # the dry run (acot load-report) lists it
    assert report.unexpected == [name] and not report.missing


def test_a_missing_official_tensor_is_an_error(official_tensors, acot_model, tmp_path):
    name = "PaliGemma/llm/layers/mlp_2/gating_einsum"
    file = _write(tmp_path, {k: v for k, v in official_tensors.items() if k != name})
    with pytest.raises(WeightsError, match=rf"missing: {name} \(for head\.expert\.layers\.0\.mlp\.gate_proj\.weight"):
        load_pretrained(acot_model, file)


def test_a_wrong_shape_is_an_error(official_tensors, acot_model, tmp_path):
    name = "implicit_action_reasoner/out_proj/1/kernel"
    file = _write(tmp_path, official_tensors | {name: torch.zeros(16, 8)})
    with pytest.raises(WeightsError, match=rf"mismatched: {name}: \(16, 8\) vs \(8, 16\)"):
        load_pretrained(acot_model, file)


def test_a_residual_agp_has_no_official_counterpart(fixture, tmp_path):
    cfg = dataclasses.replace(fixture[2].cfg, agp="residual")
    with pytest.raises(WeightsError, match=r"missing: agp\.explicit\.norm_q\.weight \(no official counterpart\)"):
        load_pretrained(ACoTPolicy(cfg), PARAMS)


def test_nnx_state_names_and_bfloat16_load(official_tensors, fixture, tmp_path):
    """openpi's save_state leaves a trailing /value on every name; official checkpoints are often bfloat16."""
    file = _write(tmp_path, {f"{k}/value": v.to(torch.bfloat16) for k, v in official_tensors.items()})
    policy = fixture[2]
    other = ACoTPolicy(policy.cfg)
    report = load_pretrained(other, file)
    assert not report.unexpected and len(report.loaded) == len(policy.state_dict())
    for name, value in policy.state_dict().items():
        torch.testing.assert_close(other.state_dict()[name], value.to(torch.bfloat16).float(), rtol=0, atol=0)


@pytest.mark.parametrize("preset", ["acot_ear", "acot_iar"])
def test_single_reasoner_checkpoints_load_into_the_ablation_presets(preset, fixture, official_tensors, tmp_path):
    """The official model with one reasoner fuses by an MLP (fc1..fc3, no activation); it still builds the coarse
    expert (`_1`, coarse_*), which an IAR-only preset does not have: reported as unexpected, not an error."""
    cfg = fixture_config(fixture[0], preset)
    gone = "implicit_action_reason" if preset == "acot_ear" else "explicit_action_reason"
    only_in_full = ("action_reasoning_fusion/", "explicit_action_reason_proj/", "implicit_action_reason_proj/")
    tensors = {k: v for k, v in official_tensors.items() if not k.startswith((gone, *only_in_full))}
    gen = torch.Generator().manual_seed(0)
    w = cfg.head_expert.width
    for i, (fan_in, fan_out) in enumerate([(2 * w, w), (w, w), (w, w)], start=1):
        tensors[f"action_reasoning_fusion/fc{i}/kernel"] = torch.randn(fan_in, fan_out, generator=gen)
        tensors[f"action_reasoning_fusion/fc{i}/bias"] = torch.randn(fan_out, generator=gen)
    policy = ACoTPolicy(cfg)
    report = load_pretrained(policy, _write(tmp_path, tensors))
    assert sorted(report.loaded) == sorted(policy.state_dict()) and not report.missing
    if preset == "acot_ear":
        assert not report.unexpected
    else:  # the coarse expert the official IAR-only model carries unused
        assert "coarse_action_in_proj/kernel" in report.unexpected
        assert "PaliGemma/llm/layers/attn/q_einsum_1/w" in report.unexpected
    own = policy.state_dict()
    torch.testing.assert_close(
        own["agp.action_reasoning_fusion.fc1.weight"], tensors["action_reasoning_fusion/fc1/kernel"].T
    )


def test_a_jax_tree_without_the_coarse_expert_is_openpis():
    assert detect_layout(["PaliGemma/llm/layers/attn/q_einsum_1/w", "action_in_proj/kernel"]) == "openpi_jax"
