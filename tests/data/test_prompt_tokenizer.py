"""Prompts against openpi's PaligemmaTokenizer, with a real Gemma-style tokenizer.json.

The expected ids reimplement openpi's `PaligemmaTokenizer.tokenize` (src/openpi/models/tokenizer.py) from reading
it, with the `tokenizers` library standing in for SentencePiece (`encode(text, add_bos=...)`):

    cleaned = prompt.strip().replace("_", " ").replace("\\n", " ")          # no lower-casing
    pi0.5:  encode(f"Task: {cleaned}, State: {bins};\\nAction: ", add_bos=True)
            bins = np.digitize(state, bins=np.linspace(-1, 1, 257)[:-1]) - 1   # unclipped
    pi0:    encode(cleaned, add_bos=True) + encode("\\n")                      # "\\n" on its own
"""

import dataclasses

import numpy as np
import pytest
from tokenizers import Tokenizer, models, normalizers, processors, trainers

from acot.config import make_config
from acot.data.pipeline import InputTransform
from acot.data.transforms import FeatureStats, Normalizer

PROMPT = "  Pick_up the\nRed cube  "  # strip, "_" and "\n" to " ", keep the case
STATE = np.array([-1.5, -1.0, 0.0, 0.999, 1.0, 2.0])


@pytest.fixture(scope="module")
def gemma_like(tmp_path_factory):
    """A BPE tokenizer.json laid out like Gemma's: " " -> "▁" normalizer, no pre-tokenizer (pieces may span words
    and newlines, as SentencePiece's), "\\n" a token of its own, and a post-processor that adds <bos>."""
    corpus = [
        "Task: Pick up the Red cube, State: 0 1 2;\nAction: ",
        "pick up the cube\n",
        "Red cube\n",
        "place the cube\n",
        "State: -1 128 255 7 99;\nAction: ",
    ] * 20
    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.normalizer = normalizers.Replace(" ", "▁")
    trainer = trainers.BpeTrainer(
        vocab_size=130,
        special_tokens=["<pad>", "<eos>", "<bos>", "<unk>"],
        initial_alphabet=list("\n▁,.:;-_0123456789abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ"),
        show_progress=False,
    )
    tok.train_from_iterator(corpus, trainer)
    tok.post_processor = processors.TemplateProcessing(single="<bos> $A", special_tokens=[("<bos>", 2)])
    folder = tmp_path_factory.mktemp("paligemma_tokenizer")
    tok.save(str(folder / "tokenizer.json"))
    return folder, Tokenizer.from_file(str(folder / "tokenizer.json"))


def sp_encode(tok: Tokenizer, text: str, add_bos: bool = False) -> list[int]:
    return [tok.token_to_id("<bos>")] * add_bos + tok.encode(text, add_special_tokens=False).ids


def openpi_ids(tok: Tokenizer, prompt: str, state: np.ndarray | None) -> list[int]:
    cleaned = prompt.strip().replace("_", " ").replace("\n", " ")
    if state is not None:
        bins = np.digitize(state, bins=np.linspace(-1, 1, 256 + 1)[:-1]) - 1
        return sp_encode(tok, f"Task: {cleaned}, State: {' '.join(map(str, bins))};\nAction: ", add_bos=True)
    return sp_encode(tok, cleaned, add_bos=True) + sp_encode(tok, "\n")


def transform(folder, pi0: bool) -> InputTransform:
    model = make_config("acot", "tiny")
    model = dataclasses.replace(model, max_token_len=128, **({"time_conditioning": "concat"} if pi0 else {}))
    n = len(STATE)
    return InputTransform(model, normalizer(n), {"base_0_rgb": "cam"}, "observation.state", True, str(folder))


def normalizer(n: int) -> Normalizer:
    """mean 0, std 1: the normalized state is the raw state / (1 + 1e-6)."""
    return Normalizer({"observation.state": FeatureStats(np.zeros(n), np.ones(n), -np.ones(n), np.ones(n))}, "mean_std")


def tokens_of(folder, pi0: bool, state: np.ndarray = STATE) -> list[int]:
    frame = {"cam": np.zeros((8, 8, 3), np.uint8), "observation.state": state, "prompt": PROMPT}
    out = transform(folder, pi0)(frame)
    return out["tokens"][out["token_mask"]].tolist()


def test_the_fixture_is_gemma_like(gemma_like):
    _, tok = gemma_like
    newline = tok.token_to_id("\n")
    assert newline is not None and tok.encode("\n", add_special_tokens=False).ids == [newline]
    assert tok.encode("cube", add_special_tokens=True).ids[0] == tok.token_to_id("<bos>")  # its own post-processor
    # The newline merges with the task text when encoded together: why openpi encodes it on its own.
    assert sp_encode(tok, "Red cube\n")[-1] != newline


def test_pi05_prompt_matches_openpi(gemma_like):
    folder, tok = gemma_like
    state = normalizer(len(STATE)).normalize("observation.state", STATE)
    # Unclipped bins: below -1 is bin -1 (a clip to [-1, 1] first would make it 0).
    assert (np.digitize(state, bins=np.linspace(-1, 1, 256 + 1)[:-1]) - 1).tolist() == [-1, 0, 128, 255, 255, 255]
    expected = openpi_ids(tok, PROMPT, state)
    assert tokens_of(folder, pi0=False) == expected
    assert expected.count(tok.token_to_id("<bos>")) == 1 and expected[0] == tok.token_to_id("<bos>")


def test_pi0_prompt_ends_with_the_newline_token(gemma_like):
    folder, tok = gemma_like
    ids = tokens_of(folder, pi0=True)
    assert ids == openpi_ids(tok, PROMPT, None)
    assert ids[0] == tok.token_to_id("<bos>") and ids[-1] == tok.token_to_id("\n")
    assert ids.count(tok.token_to_id("<bos>")) == 1
    # Sensitivity: the task and its newline encoded together, or lower-cased, give other ids.
    assert ids != sp_encode(tok, "Pick up the Red cube\n", add_bos=True)
    assert ids != openpi_ids(tok, PROMPT.lower(), None)


@pytest.mark.parametrize("preset", ["pi05", "acot", "pi0"])
def test_tiny_prompt_holds_every_metaworld_instruction_and_its_state(preset):
    """The tiny size's max_token_len must hold the whole prompt the offline byte tokenizer makes for every
    Meta-World instruction (training and held-out paraphrases) with the hand state at its widest (3-digit bins):
    a shorter one silently drops pi0.5's discretized state."""
    from acot.data.transforms import ByteTokenizer, encode_prompt
    from acot.sim.metaworld import INSTRUCTIONS

    cfg = make_config(preset, "tiny")
    state = np.full(4, 0.99) if cfg.discrete_state else None
    longest = max(len(encode_prompt(ByteTokenizer(), text, state)) for texts in INSTRUCTIONS.values() for text in texts)
    assert longest <= cfg.max_token_len


def test_truncated_prompt_warns_once_and_keeps_the_start(monkeypatch):
    from acot.data import transforms

    monkeypatch.setattr(transforms, "_WARNED_TRUNCATION", False)
    ids = list(range(1, 21))
    with pytest.warns(UserWarning, match="20 tokens is cut to the model's max_token_len=8"):
        out, mask = transforms.pad_tokens(ids, 8, 64)
    assert out.tolist() == ids[:8] and mask.all()
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        transforms.pad_tokens(ids, 8, 64)  # once per process
        out, mask = transforms.pad_tokens(ids[:5], 8, 64)
    assert out.tolist() == [*ids[:5], 0, 0, 0] and mask.tolist() == [True] * 5 + [False] * 3
