import dataclasses
import json

import pytest

from acot.config import GEMMA_150M, PRESETS, GemmaConfig, IARConfig, ModelConfig, TrajectoryConfig, make_config
from acot.sizes import PAPER_PARAMS_B, parameter_counts


@pytest.mark.parametrize("preset", list(PRESETS))
@pytest.mark.parametrize("size", ["tiny", "paper"])
def test_presets_round_trip_through_json(preset, size):
    cfg = make_config(preset, size)
    again = ModelConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert again == cfg


def test_module_switches_of_the_main_presets():
    flags = {n: (make_config(n).use_ear, make_config(n).use_iar) for n in ("pi05", "acot_ear", "acot_iar", "acot")}
    assert flags == {"pi05": (False, False), "acot_ear": (True, False), "acot_iar": (False, True), "acot": (True, True)}
    paper = make_config("acot", "paper")
    assert (paper.reference.horizon, paper.reference.shift, paper.head.horizon, paper.head.shift) == (15, 2, 10, 1)
    # The official code's numbers (acot_vla.py and its LIBERO preset).
    assert paper.iar.variant == "downsample" and paper.iar.dim == 128 and paper.iar.num_queries == 1
    assert (paper.iar.num_heads, paper.iar.share_every, paper.iar.masked) == (8, 3, False)
    assert make_config("acot_iar_query", "paper").iar.num_queries == 8
    assert make_config("acot_iar_query", "paper").iar.dim == 8 * 256
    assert (paper.agp, paper.agp_num_heads) == ("official", 4)
    assert (paper.loss_weight_ref, paper.loss_weight_head) == (1.0, 1.0)
    assert (GEMMA_150M.width, GEMMA_150M.mlp_dim) == (768, 3072)
    residual = make_config("acot_residual", "paper")
    assert (residual.agp, residual.iar.masked) == ("residual", True)
    assert make_config("pi0", "paper").time_conditioning == "concat"
    assert make_config("pi05_head600m_20steps", "paper").head.num_steps == 20


def test_invalid_configs_say_what_to_change():
    with pytest.raises(ValueError, match="head_expert.depth"):
        dataclasses.replace(
            make_config("acot", "tiny"), head_expert=GemmaConfig(width=96, depth=3, mlp_dim=8, num_heads=4, head_dim=48)
        )
    with pytest.raises(ValueError, match="variant"):
        IARConfig(variant="pooling")
    with pytest.raises(ValueError, match="horizon"):
        TrajectoryConfig(horizon=0, shift=1)
    with pytest.raises(ValueError, match="unknown model preset"):
        make_config("pi5")
    with pytest.raises(ValueError, match="unknown keys"):
        ModelConfig.from_dict({**make_config("acot").to_dict(), "ear": True})
    with pytest.raises(ValueError, match="ModelConfig.iar"):
        ModelConfig.from_dict({**make_config("acot").to_dict(), "iar": {"variant": "query", "bogus": 1}})


@pytest.mark.parametrize("preset", list(PAPER_PARAMS_B))
def test_paper_size_parameter_counts_match_the_paper(preset):
    total = parameter_counts(preset, "paper")["total"] / 1e9
    assert abs(total - PAPER_PARAMS_B[preset]) <= 0.02, f"{preset}: {total:.3f}B vs paper {PAPER_PARAMS_B[preset]}B"


def test_train_overrides_reach_the_model_config():
    """`acot train tiny --model.max-token-len 160 --model.head.horizon 30 --model.reference.horizon 20`: tyro
    parses into TrainConfig.model (a tiny LIBERO prompt with its state is longer than the tiny size's 96 tokens);
    an invalid value is the ModelConfig's own error; an unknown path names itself."""
    import tyro

    from acot.training.train import TrainConfig, override, train_preset

    preset = make_config("acot", "tiny")
    assert TrainConfig().model.max_token_len == preset.max_token_len == 96
    args = ["--model.max-token-len", "160", "--model.head.horizon", "30", "--model.reference.horizon", "20"]
    cfg = tyro.cli(TrainConfig, default=train_preset("tiny"), args=args).model
    assert (cfg.max_token_len, cfg.head.horizon, cfg.reference.horizon) == (160, 30, 20)
    assert cfg.prefix_len == preset.prefix_len + 64
    assert cfg == override(train_preset("tiny").model, {"max_token_len": 160, "head.horizon": 30,
                                                        "reference.horizon": 20})  # fmt: skip
    with pytest.raises(ValueError, match="max_token_len must be a positive integer"):
        override(preset, {"max_token_len": -1})
    with pytest.raises(ValueError, match="no field 'head.horizn'"):
        override(preset, {"head.horizn": 3})
    with pytest.raises(TypeError, match="must be a ModelConfig"):
        TrainConfig(model="acot")
