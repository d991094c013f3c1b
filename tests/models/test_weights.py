"""Pretrained starts: small random checkpoints in each supported layout, written the way each source writes them.

pi0.5 sources are an openpi-structured module (a transformers PaliGemma with its lm_head tied to the token
embedding, an action expert without embed_tokens, pi0.5's projections) saved by the same functions openpi and
LeRobot call, so the files carry their real key names, their deduplicated tied tensors and their metadata.
"""

import dataclasses
import hashlib
import json
import shutil

import numpy as np
import pytest
import torch
from huggingface_hub import save_torch_state_dict
from safetensors import safe_open
from safetensors.torch import load_file, save_file, save_model
from torch import nn
from transformers import GemmaConfig as HFGemmaConfig
from transformers import GemmaForCausalLM, PaliGemmaForConditionalGeneration

from acot.compat import installed_paligemma_name
from acot.config import make_config
from acot.data.synthetic import random_observation
from acot.models import ACoTPolicy
from acot.models.backbone import paligemma_hf_config
from acot.models.layers import AdaRMSNorm
from acot.models.weights import ACOT_ONLY, WeightsError, detect_layout, load_pretrained, paligemma_name

TINY = make_config("acot", "tiny")
EMBED = "backbone.paligemma.language_model.embed_tokens.weight"
OPENPI_LM_HEAD = "paligemma_with_expert.paligemma.lm_head.weight"


def _equal(a: dict, b: dict, names):
    for n in names:
        torch.testing.assert_close(a[n], b[n], rtol=0, atol=0, msg=n)


def _read(file) -> tuple[dict, dict]:
    """A safetensors file's tensors and metadata (to rewrite a real file with one thing changed)."""
    with safe_open(str(file), framework="pt") as f:
        return {k: f.get_tensor(k) for k in f.keys()}, f.metadata()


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
    theirs = {"backbone.paligemma." + paligemma_name(k): v for k, v in hf.state_dict().items()}
    _equal(policy.state_dict(), theirs, [n for n in policy.state_dict() if n.startswith("backbone.")])
    # The loaded vision tower + projector compute what the transformers model computes.
    obs = random_observation(TINY, 2, torch.Generator().manual_seed(0))
    images = obs.images[TINY.image_keys[0]]
    with torch.no_grad():
        ours = policy.backbone.embed_images(images)
        ref = hf.model.get_image_features(pixel_values=images)
        ref = getattr(ref, "pooler_output", ref)
    torch.testing.assert_close(ours, ref, rtol=1e-5, atol=1e-5)


def _old_hf_shards(hf, folder):
    """The PaliGemma state dict under transformers < 4.52 names, in two shards with an index."""
    folder.mkdir(exist_ok=True)
    old = {}
    for k, v in hf.state_dict().items():
        k = paligemma_name(k).replace("vision_tower.", "vision_tower.vision_model.", 1)
        old[k.replace("language_model.", "language_model.model.", 1)] = v.clone()
    keys = sorted(old)
    half = len(keys) // 2
    shards = {"model-00001-of-00002.safetensors": keys[:half], "model-00002-of-00002.safetensors": keys[half:]}
    for name, part in shards.items():
        save_file({k: old[k].contiguous() for k in part}, folder / name)
    index = {"weight_map": {k: name for name, part in shards.items() for k in part}}
    (folder / "model.safetensors.index.json").write_text(json.dumps(index))
    return folder


def test_old_hf_layout_in_shards(hf_paligemma, tmp_path):
    hf, _ = hf_paligemma
    _old_hf_shards(hf, tmp_path)
    policy = ACoTPolicy(TINY)
    report = load_pretrained(policy, tmp_path)
    assert not report.missing and len(report.loaded) == sum(n.startswith("backbone.") for n in policy.state_dict())
    (tmp_path / "model-00002-of-00002.safetensors").unlink()
    with pytest.raises(WeightsError, match="missing"):
        load_pretrained(ACoTPolicy(TINY), tmp_path)


# ------------------------------------------------------------------------------------------------ pi0.5 sources
def _openpi_name(name: str) -> str:
    """This project's name -> openpi's PyTorch name (PI0Pytorch.state_dict(), transformers 5.x PaliGemma)."""
    if name.startswith("backbone.paligemma."):
        hf_name = "paligemma_with_expert.paligemma.model." + name.removeprefix("backbone.paligemma.")
        return installed_paligemma_name(hf_name)  # the module tree is transformers' own
    if name.startswith("head.expert."):
        return "paligemma_with_expert.gemma_expert.model." + name.removeprefix("head.expert.")
    return name.removeprefix("head.")


class PaliGemmaWithExpertModel(nn.Module):
    """Built as openpi's gemma_pytorch.py builds it: a PaliGemma whose lm_head is tied to its token embedding,
    and a GemmaForCausalLM action expert whose embed_tokens is set to None (its own lm_head stays)."""

    def __init__(self, cfg):
        super().__init__()
        self.paligemma = PaliGemmaForConditionalGeneration(paligemma_hf_config(cfg))
        e = cfg.head_expert
        self.gemma_expert = GemmaForCausalLM(
            HFGemmaConfig(
                hidden_size=e.width,
                intermediate_size=e.mlp_dim,
                num_hidden_layers=e.depth,
                num_attention_heads=e.num_heads,
                num_key_value_heads=e.num_kv_heads,
                head_dim=e.head_dim,
                vocab_size=cfg.llm.vocab_size,
            )  # fmt: skip
        )
        self.gemma_expert.model.embed_tokens = None
        # pi0.5's expert norms are adaptive: openpi's patched GemmaRMSNorm holds `dense` (cond -> scale, shift, gate).
        for layer in self.gemma_expert.model.layers:
            layer.input_layernorm = AdaRMSNorm(e.width, e.width)
            layer.post_attention_layernorm = AdaRMSNorm(e.width, e.width)
        self.gemma_expert.model.norm = AdaRMSNorm(e.width, e.width)


class PI0Pytorch(nn.Module):
    """openpi's pi0.5 module tree (pi0_pytorch.py), holding the values of one of our pi05 policies."""

    def __init__(self, pi05: ACoTPolicy):
        super().__init__()
        self.paligemma_with_expert = PaliGemmaWithExpertModel(pi05.cfg)
        ours = pi05.state_dict()
        for part in ("action_in_proj", "action_out_proj", "time_mlp_in", "time_mlp_out"):
            out_dim, in_dim = ours[f"head.{part}.weight"].shape
            setattr(self, part, nn.Linear(in_dim, out_dim))
        missing, unexpected = self.load_state_dict({_openpi_name(k): v for k, v in ours.items()}, strict=False)
        # Only the two lm_heads are not ours: the VLM's shares the (loaded) embedding, the expert's is unused.
        assert not unexpected and sorted(missing) == [
            "paligemma_with_expert.gemma_expert.lm_head.weight",
            OPENPI_LM_HEAD,
        ]
        assert self.paligemma_with_expert.paligemma.lm_head.weight is (
            self.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight
        )


class PI05Policy(nn.Module):
    """LeRobot's policy: the openpi module as `self.model`, so every saved name starts with `model.`."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model


@pytest.fixture(scope="module")
def pi05_source():
    torch.manual_seed(2)
    return ACoTPolicy(make_config("pi05", "tiny")).eval()


@pytest.fixture(scope="module")
def openpi_model(pi05_source):
    return PI0Pytorch(pi05_source)


# How each source writes its pi0.5 weights, and the name the tied embedding is stored under.
PI05_WRITERS = {
    # openpi examples/convert_jax_model_to_pytorch.py: safetensors.torch.save_model(pi0_model, ...)
    "openpi": OPENPI_LM_HEAD,
    # LeRobot 0.4-0.6 PreTrainedPolicy._save_pretrained: save_model(policy, ...)
    "lerobot_save_model": "model." + OPENPI_LM_HEAD,
    # LeRobot main: huggingface_hub.save_torch_state_dict(policy.state_dict(), ...)
    "lerobot_save_torch_state_dict": "model." + OPENPI_LM_HEAD,
    # openpi names without metadata (a tool that rewrote the tensors with save_file): only the lm_head remains
    "openpi_without_metadata": OPENPI_LM_HEAD,
}


def _write_pi05(writer: str, model: nn.Module, folder):
    file = folder / "model.safetensors"
    if writer == "openpi":
        save_model(model, str(file))
    elif writer == "lerobot_save_model":
        save_model(PI05Policy(model), str(file))
    elif writer == "lerobot_save_torch_state_dict":
        save_torch_state_dict(PI05Policy(model).state_dict(), str(folder), max_shard_size="1TB")
    elif writer == "openpi_without_metadata":
        save_model(model, str(file))
        save_file(load_file(file), file)
    if writer.startswith("lerobot"):
        (folder / "config.json").write_text(json.dumps({"type": "pi05"}))
    return file


def test_pi05_writers_store_one_tensor_of_the_tied_pair(openpi_model, tmp_path):
    """What the loader has to cope with, checked on the real writers: embed_tokens is not in the file."""
    for writer, stored in PI05_WRITERS.items():
        (tmp_path / writer).mkdir()
        tensors, metadata = _read(_write_pi05(writer, openpi_model, tmp_path / writer))
        assert stored in tensors and not [k for k in tensors if "paligemma.model.language_model.embed_tokens" in k]
        alias = stored.replace("lm_head", "model.language_model.embed_tokens")
        assert (metadata or {}).get(alias) == (None if writer == "openpi_without_metadata" else stored), writer


@pytest.mark.parametrize("writer", list(PI05_WRITERS))
def test_pi05_checkpoint_initializes_both_experts(pi05_source, openpi_model, tmp_path, writer):
    file = _write_pi05(writer, openpi_model, tmp_path)
    layout = "lerobot_pi05" if writer.startswith("lerobot") else "openpi_pytorch"
    assert detect_layout(load_file(file)) == layout
    acot = ACoTPolicy(TINY)
    report = load_pretrained(acot, tmp_path)
    assert report.layout == layout and not report.missing and not report.unexpected and not report.mismatched
    assert report.tied == {EMBED: PI05_WRITERS[writer]}  # the embedding came from the tied lm_head, and says so
    assert f"{EMBED} <- {PI05_WRITERS[writer]}" in report.summary()
    src, own = pi05_source.state_dict(), acot.state_dict()
    _equal(own, src, list(src))  # backbone and head exactly as in pi0.5
    for name in own:  # the EAR starts from the pi0.5 action expert
        if name.startswith("ear.denoiser."):
            torch.testing.assert_close(own[name], src["head." + name.removeprefix("ear.denoiser.")], rtol=0, atol=0)
    # Only the ACoT-only modules start fresh.
    assert all(n.startswith(ACOT_ONLY) for n in report.initialized)
    assert {n.split(".")[0] for n in report.initialized} == {"iar", "agp"}
    # A pi0.5 target reproduces the source's actions exactly.
    target = ACoTPolicy(make_config("pi05", "tiny")).eval()
    load_pretrained(target, tmp_path)
    obs = random_observation(target.cfg, 1, torch.Generator().manual_seed(0))
    noise = torch.randn(1, target.cfg.head.horizon, target.cfg.action_dim)
    with torch.no_grad():
        torch.testing.assert_close(target.sample_actions(obs, noise=noise)["actions"],
                                   pi05_source.sample_actions(obs, noise=noise)["actions"])  # fmt: skip


def test_load_report_command_on_an_openpi_file(openpi_model, tmp_path, capsys):
    from acot.cli import main

    file = _write_pi05("openpi", openpi_model, tmp_path)
    main(["load-report", "--model", "acot", str(file)])
    out = capsys.readouterr().out
    assert "0 missing" in out and "0 mismatched" in out and "0 unexpected" in out, out
    assert f"tied: {EMBED} <- {OPENPI_LM_HEAD}" in out, out


def test_missing_and_mismatched_tensors_are_errors(openpi_model, tmp_path):
    file = _write_pi05("openpi", openpi_model, tmp_path)
    tensors, metadata = _read(file)
    save_file({k: v for k, v in tensors.items() if k != "action_out_proj.weight"}, file, metadata)
    with pytest.raises(WeightsError, match="head.action_out_proj.weight"):
        load_pretrained(ACoTPolicy(TINY), tmp_path)
    wider = dataclasses.replace(TINY, action_dim=6)
    _write_pi05("openpi", openpi_model, tmp_path)
    with pytest.raises(WeightsError, match=r"mismatched.*action_in_proj"):
        load_pretrained(ACoTPolicy(wider), tmp_path)
    report = load_pretrained(ACoTPolicy(wider), tmp_path, strict=False)
    assert any("action_in_proj.weight: (96, 8) vs (96, 6)" in m for m in report.mismatched)
    # Extra rows are only ever dropped from the token embedding: elsewhere they are a real mismatch.
    assert any("action_out_proj.weight: (8, 96) vs (6, 96)" in m for m in report.mismatched) and not report.truncated
    (tmp_path / "model.safetensors").write_bytes(b"not safetensors")
    with pytest.raises(WeightsError, match="cannot read"):
        load_pretrained(ACoTPolicy(TINY), tmp_path)


def test_wrong_paligemma_geometry_is_named(hf_paligemma, tmp_path):
    _, folder = hf_paligemma
    config = json.loads((folder / "config.json").read_text())
    config["text_config"]["num_hidden_layers"] = 99
    shutil.copytree(folder, tmp_path / "pg")
    (tmp_path / "pg/config.json").write_text(json.dumps(config))
    with pytest.raises(WeightsError, match="num_hidden_layers"):
        load_pretrained(ACoTPolicy(TINY), tmp_path / "pg")


# ------------------------------------------------------------------------------------------------ vocabulary
def _hf_paligemma_with_vocab(folder, vocab_size: int) -> PaliGemmaForConditionalGeneration:
    config = paligemma_hf_config(TINY)
    config.text_config.vocab_size = vocab_size
    hf = PaliGemmaForConditionalGeneration(config)
    hf.save_pretrained(folder)
    return hf


def test_a_larger_paligemma_vocabulary_keeps_its_first_rows(tmp_path):
    """Like google/paligemma-3b-* (257216 rows) into pi0's 257152: the padding tail of the table is dropped."""
    ours = TINY.llm.vocab_size
    hf = _hf_paligemma_with_vocab(tmp_path, ours + 64)
    policy = ACoTPolicy(TINY)
    report = load_pretrained(policy, tmp_path)
    assert not report.missing and not report.mismatched and EMBED in report.loaded
    table = hf.model.language_model.embed_tokens.weight
    torch.testing.assert_close(policy.state_dict()[EMBED], table[:ours], rtol=0, atol=0)
    assert report.truncated == {EMBED: f"{ours + 64} -> {ours} rows"}
    summary = report.summary()
    assert f"text_config.vocab_size {ours + 64}" in summary and "truncated" in summary, summary
    # The other tensors load as usual.
    theirs = {"backbone.paligemma." + paligemma_name(k): v for k, v in hf.state_dict().items()}
    _equal(policy.state_dict(), theirs, [n for n in report.loaded if n != EMBED])


def test_a_smaller_vocabulary_is_an_error(openpi_model, tmp_path):
    ours = TINY.llm.vocab_size
    _hf_paligemma_with_vocab(tmp_path / "pg", ours - 64)
    with pytest.raises(WeightsError, match=rf"text_config.vocab_size.*{ours - 64}.*{ours}"):
        load_pretrained(ACoTPolicy(TINY), tmp_path / "pg")
    # Without a config.json to check, the table itself is the mismatch.
    file = _write_pi05("openpi", openpi_model, tmp_path)
    tensors, metadata = _read(file)
    tensors[OPENPI_LM_HEAD] = tensors[OPENPI_LM_HEAD][: ours - 64].clone()
    save_file(tensors, file, metadata)
    with pytest.raises(WeightsError, match=rf"mismatched: {EMBED}: \({ours - 64}, 192\) vs \({ours}, 192\)"):
        load_pretrained(ACoTPolicy(TINY), tmp_path)


# ------------------------------------------------------------------------------------------------ bad files
def test_corrupt_files_are_named(hf_paligemma, openpi_model, tmp_path):
    (tmp_path / "openpi").mkdir()
    file = _write_pi05("openpi", openpi_model, tmp_path / "openpi")
    file.write_bytes(file.read_bytes()[: file.stat().st_size // 2])  # an interrupted download
    with pytest.raises(WeightsError, match=rf"{file}: cannot read safetensors"):
        load_pretrained(ACoTPolicy(TINY), file.parent)
    hf, _ = hf_paligemma
    shards = _old_hf_shards(hf, tmp_path / "shards")
    index = shards / "model.safetensors.index.json"
    index.write_text(json.dumps({"weight_map": ["model-00001-of-00002.safetensors"]}))
    with pytest.raises(WeightsError, match=rf"{index}: malformed shard index"):
        load_pretrained(ACoTPolicy(TINY), shards)
    (tmp_path / "config").mkdir()
    shutil.copy(file, tmp_path / "config/model.safetensors")
    (tmp_path / "config/config.json").write_text("[]")
    with pytest.raises(WeightsError, match="config.json: not a JSON object"):
        load_pretrained(ACoTPolicy(TINY), tmp_path / "config")


@pytest.mark.parametrize("dtype", [torch.int8, torch.uint8, torch.bool])
def test_non_float_tensors_are_refused(openpi_model, tmp_path, dtype):
    """A quantized or otherwise non-float file must not be cast silently into float parameters."""
    file = _write_pi05("openpi", openpi_model, tmp_path)
    tensors, metadata = _read(file)
    tensors["action_in_proj.weight"] = tensors["action_in_proj.weight"].to(dtype)
    save_file(tensors, file, metadata)
    for strict in (False, True):  # not a shape problem: an error even when the report is only inspected
        with pytest.raises(WeightsError, match=rf"{file}: action_in_proj.weight is {dtype}"):
            load_pretrained(ACoTPolicy(TINY), tmp_path, strict=strict)


def _digests(folder) -> dict:
    return {p.relative_to(folder): hashlib.sha256(p.read_bytes()).hexdigest() for p in folder.rglob("*") if p.is_file()}


def test_loading_never_modifies_the_source(hf_paligemma, openpi_model, pi05_source, tmp_path):
    from acot.training.checkpoint import save_checkpoint

    hf, hf_folder = hf_paligemma
    sources = {"hf": hf_folder, "shards": _old_hf_shards(hf, tmp_path / "shards")}
    for writer in PI05_WRITERS:
        (tmp_path / writer).mkdir()
        _write_pi05(writer, openpi_model, tmp_path / writer)
        sources[writer] = tmp_path / writer
    state = ACoTPolicy(TINY).state_dict()
    sources["acot"] = save_checkpoint(tmp_path / "run", 1, state, state, {"state": {}, "param_groups": []}, {}, {}, {})
    _hf_paligemma_with_vocab(tmp_path / "big_vocab", TINY.llm.vocab_size + 64)
    sources["big_vocab"] = tmp_path / "big_vocab"
    before = {name: _digests(folder) for name, folder in sources.items()}
    for name, folder in sources.items():
        policy = ACoTPolicy(TINY)
        load_pretrained(policy, folder)
        with torch.no_grad():  # the model's parameters must not be views of the source
            for p in policy.parameters():
                p.add_(1.0)
        assert _digests(folder) == before[name], name
    assert {n: _digests(f) for n, f in sources.items()} == before


def _openpi_norm_stats(path, state_dim=8, action_dim=7):
    rng = np.random.default_rng(0)

    def entry(n):
        q01 = rng.uniform(-2, -1, n)
        return {"mean": rng.normal(size=n).tolist(), "std": rng.uniform(0.5, 1, n).tolist(), "q01": q01.tolist(),
                "q99": (q01 + rng.uniform(1, 3, n)).tolist()}  # fmt: skip

    path.write_text(json.dumps({"norm_stats": {"state": entry(state_dim), "actions": entry(action_dim)}}))
    return path


def test_import_an_openpi_checkpoint_as_a_libero_policy(pi05_source, openpi_model, tmp_path):
    from acot.policy import CheckpointPolicy
    from acot.training.export import import_policy

    file = _write_pi05("openpi", openpi_model, tmp_path)
    stats = _openpi_norm_stats(tmp_path / "norm_stats.json")
    out = import_policy(file, tmp_path / "policy", stats, model="pi05", size="tiny")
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


def test_import_refuses_partial_sources_and_bad_stats(openpi_model, tmp_path):
    from acot.training.export import import_policy

    file = _write_pi05("openpi", openpi_model, tmp_path)
    stats = _openpi_norm_stats(tmp_path / "norm_stats.json")
    with pytest.raises(ValueError, match="does not cover"):  # ACoT's IAR/AGP are not in a pi0.5 checkpoint
        import_policy(file, tmp_path / "a", stats, model="acot", size="tiny")
    (tmp_path / "bad.json").write_text(json.dumps({"state": {}}))
    with pytest.raises(ValueError, match="not openpi norm stats"):
        import_policy(file, tmp_path / "b", tmp_path / "bad.json", size="tiny")
    with pytest.raises(KeyError, match="not model cameras"):
        import_policy(file, tmp_path / "c", stats, size="tiny", cameras={"top": "x"})
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists() and not (tmp_path / "c").exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no half-written folder left
