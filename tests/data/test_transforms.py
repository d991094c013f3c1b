import numpy as np
import pytest

from acot.data.transforms import (
    ByteTokenizer,
    FeatureStats,
    Normalizer,
    chunk_rows,
    from_delta,
    make_prompt,
    resize_with_pad,
    to_delta,
    tokenize,
)


def test_chunks_at_episode_end_repeat_the_last_row():
    # The official cut: raw[:(H - 1) * s + 1:s] of a window LeRobot clamps to the episode; nothing is masked.
    rows, valid = chunk_rows(row=95, episode_end=100, horizon=10, shift=1)
    assert rows.tolist() == [95, 96, 97, 98, 99, 99, 99, 99, 99, 99] and valid.all()
    rows, valid = chunk_rows(row=95, episode_end=100, horizon=10, shift=1, pad_steps="mask")
    assert rows.tolist() == [95, 96, 97, 98, 99, 99, 99, 99, 99, 99]
    assert valid.tolist() == [True] * 5 + [False] * 5
    rows, valid = chunk_rows(row=90, episode_end=100, horizon=15, shift=2, pad_steps="mask")
    assert rows[:5].tolist() == [90, 92, 94, 96, 98] and valid.sum() == 5
    rows, valid = chunk_rows(row=0, episode_end=100, horizon=15, shift=2, pad_steps="mask")
    assert valid.all() and rows[-1] == 28
    with pytest.raises(ValueError, match="pad_steps"):
        chunk_rows(0, 100, 10, 1, pad_steps="zero")


def test_delta_round_trip_keeps_grippers_absolute():
    rng = np.random.default_rng(0)
    actions, state = rng.normal(size=(10, 7)), rng.normal(size=8)
    mask = np.array([True] * 6 + [False])
    delta = to_delta(actions, state, mask)
    np.testing.assert_allclose(delta[:, 6], actions[:, 6])
    np.testing.assert_allclose(delta[:, :6], actions[:, :6] - state[:6])
    np.testing.assert_allclose(from_delta(delta, state, mask), actions)


@pytest.mark.parametrize("mode", ["mean_std", "quantile"])
def test_normalization_round_trip_and_json(mode, tmp_path):
    x = np.random.default_rng(0).normal(3, 2, size=(1000, 5))
    norm = Normalizer({"action": FeatureStats.of(x)}, mode)
    y = norm.normalize("action", x)
    if mode == "mean_std":
        np.testing.assert_allclose(y.mean(0), 0, atol=1e-6)
    else:
        assert (np.quantile(y, 0.01, axis=0) > -1.01).all() and (np.quantile(y, 0.99, axis=0) < 1.01).all()
    np.testing.assert_allclose(norm.unnormalize("action", y), x, atol=1e-9)
    norm.save(tmp_path / "s.json")
    again = Normalizer.load(tmp_path / "s.json")
    np.testing.assert_allclose(again.normalize("action", x), y)
    with pytest.raises(KeyError, match="observation.state"):
        again.normalize("observation.state", x)
    with pytest.raises(FileNotFoundError, match="acot stats"):
        Normalizer.load(tmp_path / "missing.json")


def test_resize_with_pad_keeps_aspect():
    img = np.full((40, 80, 3), 200, dtype=np.uint8)
    out = resize_with_pad(img, 32)
    assert out.shape == (32, 32, 3)
    assert out[0].max() == 0 and out[-1].max() == 0  # letterboxed top and bottom
    assert out[16, 16, 0] == 200


def test_prompt_and_tokens():
    state = np.array([-1.2, -1.0, 0.0, 0.999])
    assert make_prompt(" Pick_up the\ncube ", state) == "Task: Pick up the cube, State: -1 0 128 255;\nAction: "
    assert make_prompt("Pick_up the cube", state, "lowercase").startswith("Task: pick up the cube, State: 0 0 128 255;")
    ids, mask = tokenize(ByteTokenizer(), "Pick the cube", state, 16, 512)
    assert ids.shape == (16,) and mask.all() and ids[0] == 1
    ids, mask = tokenize(ByteTokenizer(), "hi", None, 8, 512)  # pi0: BOS, "hi", then "\n" without a BOS
    assert mask.sum() == 4 and ids[:4].tolist() == [1, ord("h") + 2, ord("i") + 2, ord("\n") + 2]
    assert (ids[4:] == 0).all()
    with pytest.raises(ValueError, match="vocab size"):
        tokenize(ByteTokenizer(), "hi", None, 8, 100)


def test_local_tokenizer_json_is_used_for_prompts(tmp_path):
    """A tokenizer.json in a local folder (the PaliGemma layout) drives the prompt ids, with <bos> first."""
    from tokenizers import Tokenizer, models, pre_tokenizers

    from acot.data.pipeline import make_tokenizer

    vocab = {"<pad>": 0, "<eos>": 1, "<bos>": 2, "<unk>": 3, "pick": 4, "the": 5, "cube": 6, "\n": 7}
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.WhitespaceSplit()
    tok.add_special_tokens(["<bos>", "<eos>", "<pad>"])
    tok.save(str(tmp_path / "tokenizer.json"))
    hf = make_tokenizer(str(tmp_path))
    assert hf.vocab_size == len(vocab)
    ids, mask = tokenize(hf, "pick the cube", None, max_len=8, vocab_size=len(vocab))
    assert ids.tolist()[:4] == [2, 4, 5, 6] and mask.sum() >= 4  # (WhitespaceSplit drops the "\n")
    with pytest.raises(ValueError, match="vocab size"):
        tokenize(hf, "pick", None, max_len=8, vocab_size=4)
    with pytest.raises(FileNotFoundError, match="tokenizer.json"):
        make_tokenizer(str(tmp_path / "missing"))


def test_configs_and_checkpoints_with_the_former_style_names_still_load():
    from acot.data.dataset import DataConfig
    from acot.data.transforms import prompt_style_of

    old = DataConfig(augment_style="legacy", prompt_style="legacy")
    assert (old.augment_style, old.prompt_style) == ("all_cameras", "lowercase")
    assert prompt_style_of({"prompt_style": "legacy"}) == prompt_style_of({}) == "lowercase"
    assert prompt_style_of({"prompt_style": "openpi"}) == "openpi"
    with pytest.raises(ValueError, match="prompt_style"):
        DataConfig(prompt_style="shouting")
