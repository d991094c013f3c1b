"""Pretrained starts: small random checkpoints in each supported layout, with that layout's real key names."""

import dataclasses
import json

import numpy as np
import pytest
import torch
from safetensors.torch import save_file
from transformers import PaliGemmaForConditionalGeneration

from acot.config import make_config
from acot.data.synthetic import random_observation
from acot.models import ACoTPolicy
from acot.models.backbone import paligemma_hf_config
from acot.models.weights import WeightsError, detect_layout, load_pretrained

TINY = make_config("acot", "tiny")


def _equal(a: dict, b: dict, names):
    for n in names:
        torch.testing.assert_close(a[n], b[n], rtol=0, atol=0, msg=n)


@pytest.fixture(scope="module")
def hf_paligemma(tmp_path_factory):
    torch.manual_seed(1)
    hf = PaliGemmaForConditionalGeneration(paligemma_hf_config(TINY)).eval()
    folder = tmp_path_factory.mktemp("paligemma")
    hf.save_pretrained(folder)
    return hf, folder


def test_hf_paligemma_folder_loads_into_the_vlm(hf_paligemma):
    hf, folder = hf_paligemma
    policy = ACoTPolicy(TINY).eval()
    report = load_pretrained(policy, folder)
    assert report.layout == "hf_paligemma" and not report.missing and not report.mismatched
    assert all(n.startswith("backbone.") for n in report.loaded)
    assert {n.split(".")[0] for n in report.initialized} == {"head", "ear", "iar", "agp"}
    theirs = {"backbone.paligemma." + k.removeprefix("model."): v for k, v in hf.state_dict().items()}
    _equal(policy.state_dict(), theirs, [n for n in policy.state_dict() if n.startswith("backbone.")])
    # The loaded vision tower + projector compute what the transformers model computes.
    obs = random_observation(TINY, 2, torch.Generator().manual_seed(0))
    images = obs.images[TINY.image_keys[0]]
    with torch.no_grad():
        ours = policy.backbone.embed_images(images)
        ref = hf.model.get_image_features(pixel_values=images)
        ref = getattr(ref, "pooler_output", ref)
    torch.testing.assert_close(ours, ref, rtol=1e-5, atol=1e-5)


def test_old_hf_layout_in_shards(hf_paligemma, tmp_path):
    hf, _ = hf_paligemma
    old = {}
    for k, v in hf.state_dict().items():
        k = k.removeprefix("model.").replace("vision_tower.", "vision_tower.vision_model.", 1)
        old[k.replace("language_model.", "language_model.model.", 1)] = v.clone()
    keys = sorted(old)
    half = len(keys) // 2
    shards = {"model-00001-of-00002.safetensors": keys[:half], "model-00002-of-00002.safetensors": keys[half:]}
    for name, part in shards.items():
        save_file({k: old[k].contiguous() for k in part}, tmp_path / name)
    index = {"weight_map": {k: name for name, part in shards.items() for k in part}}
    (tmp_path / "model.safetensors.index.json").write_text(json.dumps(index))
    policy = ACoTPolicy(TINY)
    report = load_pretrained(policy, tmp_path)
    assert not report.missing and len(report.loaded) == sum(n.startswith("backbone.") for n in policy.state_dict())
    (tmp_path / "model-00002-of-00002.safetensors").unlink()
    with pytest.raises(WeightsError, match="missing"):
        load_pretrained(ACoTPolicy(TINY), tmp_path)


def _as_openpi(pi05: ACoTPolicy) -> dict:
    """A pi0.5 state dict under openpi's PyTorch names (transformers >= 4.52 PaliGemma inside)."""
    out = {}
    for k, v in pi05.state_dict().items():
        if k.startswith("backbone.paligemma."):
            out["paligemma_with_expert.paligemma.model." + k.removeprefix("backbone.paligemma.")] = v.clone()
        elif k.startswith("head.expert."):
            out["paligemma_with_expert.gemma_expert.model." + k.removeprefix("head.expert.")] = v.clone()
        else:
            out[k.removeprefix("head.")] = v.clone()
    embed = out["paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"]
    out["paligemma_with_expert.paligemma.lm_head.weight"] = embed.clone()  # tied in the source, ignored here
    out["paligemma_with_expert.gemma_expert.lm_head.weight"] = torch.zeros(3, TINY.head_expert.width)
    return out


@pytest.fixture(scope="module")
def pi05_source():
    torch.manual_seed(2)
    return ACoTPolicy(make_config("pi05", "tiny")).eval()


@pytest.mark.parametrize("layout", ["openpi_pytorch", "lerobot_pi05"])
def test_pi05_checkpoint_initializes_both_experts(pi05_source, tmp_path, layout):
    tensors = _as_openpi(pi05_source)
    if layout == "lerobot_pi05":
        tensors = {"model." + k: v for k, v in tensors.items()}
    save_file({k: v.contiguous() for k, v in tensors.items()}, tmp_path / "model.safetensors")
    (tmp_path / "config.json").write_text(json.dumps({"type": "pi05"}))
    assert detect_layout(tensors) == layout
    acot = ACoTPolicy(TINY)
    report = load_pretrained(acot, tmp_path)
    assert report.layout == layout and not report.missing and not report.unexpected
    src, own = pi05_source.state_dict(), acot.state_dict()
    _equal(own, src, list(src))  # backbone and head exactly as in pi0.5
    for name in own:  # the EAR starts from the pi0.5 action expert
        if name.startswith("ear.denoiser."):
            torch.testing.assert_close(own[name], src["head." + name.removeprefix("ear.denoiser.")], rtol=0, atol=0)
    fresh = {n.split(".")[0] if not n.startswith("ear.") else ".".join(n.split(".")[:2]) for n in report.initialized}
    assert fresh == {"iar", "agp", "ear.ref_proj_in", "ear.ref_proj_out"}  # only the ACoT-only modules start fresh
    # A pi0.5 target reproduces the source's actions exactly.
    target = ACoTPolicy(make_config("pi05", "tiny")).eval()
    load_pretrained(target, tmp_path)
    obs = random_observation(target.cfg, 1, torch.Generator().manual_seed(0))
    noise = torch.randn(1, target.cfg.head.horizon, target.cfg.action_dim)
    with torch.no_grad():
        torch.testing.assert_close(target.sample_actions(obs, noise=noise)["actions"],
                                   pi05_source.sample_actions(obs, noise=noise)["actions"])  # fmt: skip


def test_missing_and_mismatched_tensors_are_errors(pi05_source, tmp_path):
    tensors = _as_openpi(pi05_source)
    del tensors["action_out_proj.weight"]
    save_file({k: v.contiguous() for k, v in tensors.items()}, tmp_path / "model.safetensors")
    with pytest.raises(WeightsError, match="head.action_out_proj.weight"):
        load_pretrained(ACoTPolicy(TINY), tmp_path)
    wider = dataclasses.replace(TINY, action_dim=6)
    tensors = _as_openpi(pi05_source)
    save_file({k: v.contiguous() for k, v in tensors.items()}, tmp_path / "model.safetensors")
    with pytest.raises(WeightsError, match=r"mismatched.*action_in_proj"):
        load_pretrained(ACoTPolicy(wider), tmp_path)
    report = load_pretrained(ACoTPolicy(wider), tmp_path, strict=False)
    assert any("action_in_proj.weight: (96, 8) vs (96, 6)" in m for m in report.mismatched)
    (tmp_path / "model.safetensors").write_bytes(b"not safetensors")
    with pytest.raises(WeightsError, match="cannot read"):
        load_pretrained(ACoTPolicy(TINY), tmp_path)


def test_wrong_paligemma_geometry_is_named(hf_paligemma, tmp_path):
    _, folder = hf_paligemma
    config = json.loads((folder / "config.json").read_text())
    config["text_config"]["num_hidden_layers"] = 99
    import shutil

    shutil.copytree(folder, tmp_path / "pg")
    (tmp_path / "pg/config.json").write_text(json.dumps(config))
    with pytest.raises(WeightsError, match="num_hidden_layers"):
        load_pretrained(ACoTPolicy(TINY), tmp_path / "pg")


def _openpi_norm_stats(path, state_dim=8, action_dim=7):
    rng = np.random.default_rng(0)

    def entry(n):
        q01 = rng.uniform(-2, -1, n)
        return {"mean": rng.normal(size=n).tolist(), "std": rng.uniform(0.5, 1, n).tolist(), "q01": q01.tolist(),
                "q99": (q01 + rng.uniform(1, 3, n)).tolist()}  # fmt: skip

    path.write_text(json.dumps({"norm_stats": {"state": entry(state_dim), "actions": entry(action_dim)}}))
    return path


def test_import_an_openpi_checkpoint_as_a_libero_policy(pi05_source, tmp_path):
    from acot.policy import CheckpointPolicy
    from acot.training.export import import_policy

    save_file({k: v.contiguous() for k, v in _as_openpi(pi05_source).items()}, tmp_path / "model.safetensors")
    stats = _openpi_norm_stats(tmp_path / "norm_stats.json")
    out = import_policy(tmp_path / "model.safetensors", tmp_path / "policy", stats, model="pi05", size="tiny")
    policy = CheckpointPolicy(out)
    _equal(policy.model.state_dict(), pi05_source.state_dict(), pi05_source.state_dict())
    assert policy.metadata["frame_keys"] == ["observation.images.image", "observation.images.wrist_image",
                                             "observation.state", "prompt"]  # fmt: skip
    rng = np.random.default_rng(1)
    frame = {
        "observation.images.image": rng.integers(0, 255, (224, 224, 3), dtype=np.uint8),
        "observation.images.wrist_image": rng.integers(0, 255, (224, 224, 3), dtype=np.uint8),
        "observation.state": rng.normal(size=8).astype(np.float32),
        "prompt": "put the bowl on the plate",
    }
    actions = policy.infer(frame)["actions"]
    assert actions.shape == (TINY.head.horizon, 7) and np.isfinite(actions).all()
    # Unnormalized with openpi's quantiles: normalized [-1, 1] maps onto [q01, q99].
    q = json.loads(stats.read_text())["norm_stats"]["actions"]
    lo, hi = np.array(q["q01"]), np.array(q["q99"])
    assert ((actions > lo - 2 * (hi - lo)) & (actions < hi + 2 * (hi - lo))).all()


def test_import_refuses_partial_sources_and_bad_stats(pi05_source, tmp_path):
    from acot.training.export import import_policy

    save_file({k: v.contiguous() for k, v in _as_openpi(pi05_source).items()}, tmp_path / "model.safetensors")
    stats = _openpi_norm_stats(tmp_path / "norm_stats.json")
    with pytest.raises(ValueError, match="does not cover"):  # ACoT's IAR/AGP are not in a pi0.5 checkpoint
        import_policy(tmp_path / "model.safetensors", tmp_path / "a", stats, model="acot", size="tiny")
    (tmp_path / "bad.json").write_text(json.dumps({"state": {}}))
    with pytest.raises(ValueError, match="not openpi norm stats"):
        import_policy(tmp_path / "model.safetensors", tmp_path / "b", tmp_path / "bad.json", size="tiny")
    with pytest.raises(KeyError, match="not model cameras"):
        import_policy(tmp_path / "model.safetensors", tmp_path / "c", stats, size="tiny", cameras={"top": "x"})
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists() and not (tmp_path / "c").exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no half-written folder left
