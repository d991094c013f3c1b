"""Frozen model configs and the named presets of the paper's ablations.

Sizes are config, not code: every preset exists at a "paper" size (SigLIP So400m/14 + Gemma 2B + Gemma-300M
experts, the numbers of the paper's Sec. 4.1) and a "tiny" size that trains on two CPU cores. A preset is a
function of the size; `make_config(name, size)` is the one entry point, and `dataclasses.replace` (or the CLI's
overrides) changes any field of the result.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

IARVariant = Literal["query", "attention_pooling", "downsample"]
AGPVariant = Literal["official", "residual"]
TimeConditioning = Literal["adarms", "concat"]
SizeName = Literal["paper", "tiny"]
HeadReferenceMode = Literal["teacher", "ear_sample", "noisy_truth", "ear_one_step"]


def _positive(obj: object, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not isinstance(value, int) or value <= 0:
            raise ValueError(f"{type(obj).__name__}.{name} must be a positive integer, got {value!r}")


@dataclass(frozen=True)
class VisionConfig:
    """SigLIP vision tower (transformers `SiglipVisionModel`, no pooling head, as in PaliGemma)."""

    width: int = 1152
    depth: int = 27
    mlp_dim: int = 4304
    num_heads: int = 16
    patch_size: int = 14
    image_size: int = 224

    def __post_init__(self) -> None:
        _positive(self, "width", "depth", "mlp_dim", "num_heads", "patch_size", "image_size")
        if self.width % self.num_heads:
            raise ValueError(f"VisionConfig.width={self.width} must be divisible by num_heads={self.num_heads}")
        if self.image_size % self.patch_size:
            raise ValueError(
                f"VisionConfig.image_size={self.image_size} must be a multiple of patch_size={self.patch_size}"
            )

    @property
    def tokens_per_image(self) -> int:
        return (self.image_size // self.patch_size) ** 2


@dataclass(frozen=True)
class GemmaConfig:
    """A Gemma decoder stack: the VLM's language model or an action expert.

    The attention geometry (heads, kv_heads, head_dim) of an action expert must equal the VLM's, because expert
    layer i concatenates its own keys/values with the cached keys/values of VLM layer i.
    """

    width: int = 2048
    depth: int = 18
    mlp_dim: int = 16384
    num_heads: int = 8
    num_kv_heads: int = 1
    head_dim: int = 256
    vocab_size: int = 257152  # only read for the VLM (token embedding); the PaliGemma tokenizer's size

    def __post_init__(self) -> None:
        _positive(self, "width", "depth", "mlp_dim", "num_heads", "num_kv_heads", "head_dim", "vocab_size")
        if self.num_heads % self.num_kv_heads:
            raise ValueError(
                f"GemmaConfig.num_heads={self.num_heads} must be a multiple of num_kv_heads={self.num_kv_heads}"
            )

    @property
    def kv_dim(self) -> int:
        return self.num_kv_heads * self.head_dim


# Gemma sizes used by pi0 / pi0.5 and the paper (Sec. 4.1, appendix Table "parameters and denoise steps").
GEMMA_2B = GemmaConfig()
GEMMA_300M = GemmaConfig(width=1024, depth=18, mlp_dim=4096)
# Matched-parameter baselines of the appendix: a head as large as head + EAR together (~600M).
GEMMA_600M = GemmaConfig(width=1536, depth=18, mlp_dim=6144)
# EAR scaling of the appendix ("via adjusting hidden size"), as the official code's gemma variants.
GEMMA_150M = GemmaConfig(width=768, depth=18, mlp_dim=3072)
GEMMA_250M = GemmaConfig(width=896, depth=18, mlp_dim=3584)
GEMMA_500M = GemmaConfig(width=1408, depth=18, mlp_dim=5632)

TINY_VISION = VisionConfig(width=96, depth=2, mlp_dim=384, num_heads=4, patch_size=14, image_size=112)
TINY_LLM = GemmaConfig(width=192, depth=4, mlp_dim=768, num_heads=4, num_kv_heads=1, head_dim=48, vocab_size=512)
TINY_EXPERT = GemmaConfig(width=96, depth=4, mlp_dim=384, num_heads=4, num_kv_heads=1, head_dim=48)
TINY_EXPERT_2X = GemmaConfig(width=144, depth=4, mlp_dim=576, num_heads=4, num_kv_heads=1, head_dim=48)


@dataclass(frozen=True)
class IARConfig:
    """Implicit Action Reasoner (paper Sec. 3.3, Table "KV-cache interaction strategies").

    Defaults follow the official extractors (acot_vla.py): the downsample variant attends in d' = head_dim / 2
    (128 at paper size) with the VLM's 8 heads; the query and attention-pooling variants attend in
    num_heads * head_dim (2048); projectors are shared by groups of 3 layers.
    """

    variant: IARVariant = "downsample"
    num_queries: int = 1  # M (official: 1 for downsample, 8 for query; attention pooling has one, the mean key)
    dim: int = 128  # attention width: d' for downsample, num_heads * head_dim for the other two
    num_heads: int = 8
    # Layers i and j share one set of projectors when i // share_every == j // share_every (1 = no sharing).
    share_every: int = 3
    # Official: the queries attend to every prefix token, padding and absent cameras included. True masks them.
    masked: bool = False

    def __post_init__(self) -> None:
        _positive(self, "num_queries", "dim", "num_heads", "share_every")
        if self.variant not in ("query", "attention_pooling", "downsample"):
            raise ValueError(f"IARConfig.variant={self.variant!r}: choose 'query', 'attention_pooling' or 'downsample'")
        if self.dim % self.num_heads:
            raise ValueError(f"IARConfig.dim={self.dim} must be divisible by num_heads={self.num_heads}")
        if self.variant == "attention_pooling" and self.num_queries != 1:
            raise ValueError("IARConfig.num_queries must be 1 for attention_pooling (its query is the mean key)")


@dataclass(frozen=True)
class TrajectoryConfig:
    """One flow-matching trajectory: the EAR's coarse reference or the action head's chunk."""

    horizon: int
    shift: int  # frames between consecutive steps of the trajectory, relative to the demonstration
    num_steps: int = 10  # Euler steps at inference

    def __post_init__(self) -> None:
        _positive(self, "horizon", "shift", "num_steps")

    @property
    def span(self) -> int:
        """Frames of the demonstration this trajectory covers (the paper's "equivalent horizon")."""
        return self.horizon * self.shift


@dataclass(frozen=True)
class HeadReferenceConfig:
    """What guides the action head in training (the reference embedded into Z_ex); inference always uses the EAR's.

    teacher       the ground-truth reference (the official recipe; the head never sees an imperfect one)
    ear_sample    the EAR's own reference, sampled without gradient in `sample_steps` Euler steps from the pass's
                  reference noise (what a rollout feeds the head, at a few steps' cost)
    noisy_truth   the ground truth plus Gaussian noise of `noise_std` per action dim (normalized space), meant to
                  match the EAR's measured error: `acot action-errors` prints the EAR reference's RMS per dim
    ear_one_step  the EAR's one-step estimate x_t - t v of the training pass (free; detached, so the head loss
                  never reshapes the EAR's velocity field, only its action_in_proj as under teacher forcing)

    The first round(fraction * batch) samples of each batch get the option's reference, the rest the ground truth.
    """

    mode: HeadReferenceMode = "teacher"
    fraction: float = 1.0
    sample_steps: int = 2  # ear_sample: Euler steps of the no-grad EAR sample (inference uses reference.num_steps)
    # noisy_truth: std per leading action dim; dims past its length get none (padding dims of a smaller robot)
    noise_std: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        modes = ("teacher", "ear_sample", "noisy_truth", "ear_one_step")
        if self.mode not in modes:
            raise ValueError(f"HeadReferenceConfig.mode={self.mode!r}: choose one of {', '.join(modes)}")
        if not 0.0 <= self.fraction <= 1.0:
            raise ValueError(f"HeadReferenceConfig.fraction={self.fraction} must be in [0, 1]")
        _positive(self, "sample_steps")
        if any(not s >= 0 for s in self.noise_std):
            raise ValueError(f"HeadReferenceConfig.noise_std={self.noise_std} must be >= 0")
        if self.mode == "noisy_truth" and not any(s > 0 for s in self.noise_std):
            raise ValueError("HeadReferenceConfig: mode 'noisy_truth' needs a positive noise_std (per action dim; "
                             "`acot action-errors` prints the EAR reference's RMS per dim)")  # fmt: skip


@dataclass(frozen=True)
class LoraConfig:
    """Low-rank adapters on one kind of Gemma stack, with openpi's semantics (src/openpi/models/lora.py).

    Every attention projection (q, k, v, out) and FFN projection (gate, up, down) of the stack gets factors
    `lora_a` / `lora_b`, both drawn from normal(init_std) as openpi does (not peft's zero B). The attention adds
    `scaling * x a b` with scaling alpha / rank (alpha / sqrt(rank) with rslora); openpi's FeedForward adds x a b
    unscaled, whatever alpha is (the same for its variants, whose alpha equals the rank). See acot.models.lora.
    """

    rank: int = 16
    alpha: float = 16.0
    rslora: bool = False
    init_std: float = 0.01

    def __post_init__(self) -> None:
        _positive(self, "rank")
        if not self.alpha > 0:
            raise ValueError(f"LoraConfig.alpha={self.alpha} must be > 0")
        if not self.init_std >= 0:
            raise ValueError(f"LoraConfig.init_std={self.init_std} must be >= 0")

    @property
    def scaling(self) -> float:
        """What the attention's LoRA product is multiplied by."""
        return self.alpha / math.sqrt(self.rank) if self.rslora else self.alpha / self.rank


# openpi's LoRA variants: gemma_2b_lora (the VLM's LLM) and gemma_300m_lora (the action expert).
LORA_GEMMA_2B = LoraConfig(rank=16, alpha=16.0)
LORA_GEMMA_300M = LoraConfig(rank=32, alpha=32.0)
LORA_TARGETS = ("llm", "experts")


@dataclass(frozen=True)
class ModelConfig:
    vision: VisionConfig = field(default_factory=VisionConfig)
    llm: GemmaConfig = GEMMA_2B
    head_expert: GemmaConfig = GEMMA_300M
    head: TrajectoryConfig = TrajectoryConfig(horizon=10, shift=1)
    # EAR is on iff `ear_expert` is set.
    ear_expert: GemmaConfig | None = GEMMA_300M
    reference: TrajectoryConfig = TrajectoryConfig(horizon=15, shift=2)
    # IAR is on iff `iar` is set.
    iar: IARConfig | None = field(default_factory=IARConfig)
    # "adarms": pi0.5 (time through adaptive RMSNorm, state as prompt text); "concat": pi0 (action+time MLP,
    # continuous state token).
    time_conditioning: TimeConditioning = "adarms"
    # "official": acot_vla.py's UnifiedAttentionModules (cross-attention, Linear([a; S]) per guidance, self-attention
    # fusion; no norm, residual or positions). "residual": this project's pre-norm residual blocks with RoPE on
    # frame time in the explicit cross-attention and masked padding.
    agp: AGPVariant = "official"
    image_keys: tuple[str, ...] = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")  # the model's cameras
    action_dim: int = 32  # actions are zero-padded to this width (openpi's 32)
    state_dim: int = 32  # the state, likewise
    max_token_len: int = 200  # prompt tokens (pi0.5's prompt ends with the discretized state); longer ones are cut
    agp_num_heads: int = 4  # the official UnifiedAttentionModules use 4
    # The official compute_loss returns L_ref + L_head (its comment says 0.5 / 0.5, the paper's lambdas; the same
    # up to the learning rate).
    loss_weight_ref: float = 1.0  # lambda_1
    loss_weight_head: float = 1.0  # lambda_2
    freeze_llm: bool = False  # the Gemma LLM of the VLM (not SigLIP or its projector, not the experts)
    freeze_llm_embedder: bool = True  # with freeze_llm or lora_llm: the token embedding too (official default)
    # What guides the head in training (default: teacher forcing, as the official code; see HeadReferenceConfig).
    head_reference: HeadReferenceConfig = HeadReferenceConfig()
    # LoRA on the VLM's LLM, and on the action experts (the head's and the EAR's); None = no LoRA. A LoRA'd stack is
    # frozen except its factors (openpi's low-memory freeze filter): see acot.models.lora and `with_lora`.
    lora_llm: LoraConfig | None = None
    lora_experts: LoraConfig | None = None

    def __post_init__(self) -> None:
        _positive(self, "action_dim", "state_dim", "max_token_len", "agp_num_heads")
        if not self.image_keys:
            raise ValueError("ModelConfig.image_keys is empty: the model needs at least one camera")
        if len(set(self.image_keys)) != len(self.image_keys):
            raise ValueError(f"ModelConfig.image_keys has duplicates: {self.image_keys}")
        if self.time_conditioning not in ("adarms", "concat"):
            raise ValueError(f"ModelConfig.time_conditioning={self.time_conditioning!r}: choose 'adarms' or 'concat'")
        experts = {"head_expert": self.head_expert}
        if self.ear_expert is not None:
            experts["ear_expert"] = self.ear_expert
        for name, expert in experts.items():
            for attr in ("depth", "num_heads", "num_kv_heads", "head_dim"):
                if getattr(expert, attr) != getattr(self.llm, attr):
                    raise ValueError(
                        f"ModelConfig.{name}.{attr}={getattr(expert, attr)} must equal llm.{attr}="
                        f"{getattr(self.llm, attr)}: expert layer i attends to the cached keys/values of VLM layer i"
                    )
        if self.agp not in ("official", "residual"):
            raise ValueError(f"ModelConfig.agp={self.agp!r}: choose 'official' or 'residual'")
        if self.iar is not None and self.llm.depth % self.iar.share_every:
            raise ValueError(
                f"iar.share_every={self.iar.share_every} must divide llm.depth={self.llm.depth} (projector groups)"
            )
        if self.uses_agp and self.head_expert.width % self.agp_num_heads:
            raise ValueError(
                f"head_expert.width={self.head_expert.width} must be divisible by agp_num_heads={self.agp_num_heads}"
            )
        if self.loss_weight_head <= 0 or self.loss_weight_ref < 0:
            raise ValueError("loss_weight_head must be > 0 and loss_weight_ref >= 0")
        ref = self.head_reference
        if ref.mode != "teacher" and not self.use_ear:
            raise ValueError(f"head_reference.mode={ref.mode!r} needs the EAR (ear_expert): without it there is no "
                             "reference to guide the head")  # fmt: skip
        if len(ref.noise_std) > self.action_dim:
            raise ValueError(f"head_reference.noise_std has {len(ref.noise_std)} entries, the model {self.action_dim} "
                             "action dims")  # fmt: skip

    @property
    def use_ear(self) -> bool:
        return self.ear_expert is not None

    @property
    def use_iar(self) -> bool:
        return self.iar is not None

    @property
    def uses_agp(self) -> bool:
        """Action-Guided Prediction is the head's input path whenever there is any guidance to attend to."""
        return self.use_ear or self.use_iar

    @property
    def discrete_state(self) -> bool:
        """pi0.5 writes the discretized state into the prompt; pi0 feeds a continuous state token."""
        return self.time_conditioning == "adarms"

    @property
    def prefix_len(self) -> int:
        return len(self.image_keys) * self.vision.tokens_per_image + self.max_token_len

    def to_dict(self) -> dict:
        """As a JSON-able dict. `head_reference` (training only) is written only when it is not teacher forcing,
        and `lora_llm` / `lora_experts` only when set, so a teacher-forced model without LoRA has the dict it had
        before the options existed (the golden fixtures' configs and earlier checkpoints compare equal); from_dict
        fills them back with their defaults."""
        data = dataclasses.asdict(self)
        if self.head_reference == HeadReferenceConfig():
            del data["head_reference"]
        for name in ("lora_llm", "lora_experts"):
            if data[name] is None:
                del data[name]
        return data

    @property
    def has_lora(self) -> bool:
        return self.lora_llm is not None or self.lora_experts is not None

    @classmethod
    def from_dict(cls, data: dict) -> ModelConfig:
        """Inverse of `to_dict`; unknown or missing keys are errors that name the key."""
        return _from_dict(cls, data, "ModelConfig")


def _from_dict(cls: type, data: object, where: str):
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected a JSON object, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"{where}: unknown keys {unknown}; known keys are {sorted(fields)}")
    nested = {
        "vision": VisionConfig,
        "llm": GemmaConfig,
        "head_expert": GemmaConfig,
        "ear_expert": GemmaConfig,
        "head": TrajectoryConfig,
        "reference": TrajectoryConfig,
        "iar": IARConfig,
        "head_reference": HeadReferenceConfig,
        "lora_llm": LoraConfig,
        "lora_experts": LoraConfig,
    }
    kwargs = {}
    for key, value in data.items():
        sub = nested.get(key) if cls is ModelConfig else None
        if sub is not None and value is not None:
            value = _from_dict(sub, value, f"{where}.{key}")
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[key] = value
    try:
        return cls(**kwargs)
    except TypeError as exc:  # a missing required field
        raise ValueError(f"{where}: {exc}") from None


# --------------------------------------------------------------------------------------------------- presets
def _base(size: SizeName) -> ModelConfig:
    if size == "paper":
        return ModelConfig()
    if size == "tiny":
        return ModelConfig(
            vision=TINY_VISION,
            llm=TINY_LLM,
            head_expert=TINY_EXPERT,
            ear_expert=TINY_EXPERT,
            iar=_iar(size),
            image_keys=("base_0_rgb", "wrist_0_rgb"),
            action_dim=8,
            state_dim=8,
            # the pi0.5 prompt with the byte tokenizer: Meta-World's (4-dim state) is at most 83 tokens
            max_token_len=96,
        )
    raise ValueError(f"unknown size {size!r}: choose 'paper' or 'tiny'")


def _iar(size: SizeName, variant: IARVariant = "downsample") -> IARConfig:
    """The official extractor of each variant, at the VLM geometry of the size."""
    llm = GEMMA_2B if size == "paper" else TINY_LLM
    share = 3 if size == "paper" else 2  # the tiny LLM's 4 layers: two groups of 2
    if variant == "downsample":
        return IARConfig(variant, num_queries=1, dim=llm.head_dim // 2, num_heads=llm.num_heads, share_every=share)
    queries = 8 if variant == "query" else 1
    return IARConfig(variant, queries, dim=llm.num_heads * llm.head_dim, num_heads=llm.num_heads, share_every=share)


def _expert_2x(size: SizeName) -> GemmaConfig:
    return GEMMA_600M if size == "paper" else TINY_EXPERT_2X


def _replace(cfg: ModelConfig, **changes) -> ModelConfig:
    return dataclasses.replace(cfg, **changes)


def _residual(cfg: ModelConfig, s: SizeName) -> ModelConfig:
    """This project's own AGP and IAR choices: residual pre-norm AGP with frame-time RoPE, masked IAR."""
    iar = None if cfg.iar is None else dataclasses.replace(cfg.iar, masked=True)
    return _replace(cfg, agp="residual", agp_num_heads=8 if s == "paper" else 4, iar=iar)


def _pi05(s: SizeName) -> ModelConfig:
    return _replace(_base(s), ear_expert=None, iar=None)


def _pi0(s: SizeName) -> ModelConfig:
    # tiny too: pi0 prompts the instruction alone, and the longest Meta-World one is 44 byte tokens
    return _replace(_pi05(s), time_conditioning="concat", max_token_len=48)


def _acot_ear(s: SizeName) -> ModelConfig:
    return _replace(_base(s), iar=None)


def _acot_iar(s: SizeName, variant: IARVariant = "downsample") -> ModelConfig:
    return _replace(_base(s), ear_expert=None, iar=_iar(s, variant))


def _pi05_head600m(s: SizeName, steps: int = 10) -> ModelConfig:
    return _replace(_pi05(s), head_expert=_expert_2x(s), head=TrajectoryConfig(horizon=10, shift=1, num_steps=steps))


def _acot_ear_5steps(s: SizeName) -> ModelConfig:
    return _replace(
        _acot_ear(s),
        head=TrajectoryConfig(horizon=10, shift=1, num_steps=5),
        reference=TrajectoryConfig(horizon=15, shift=2, num_steps=5),
    )


# Beyond the paper: head references other than teacher forcing. The noise scale is the RMS error per
# action dim of the quickstart's from-scratch acot EAR on Meta-World frames it was not trained on (z-score units;
# `acot action-errors runs/quickstart/acot_seed0/train/step_002000 --root FRAMES`, 256 frames). FRAMES were
# `acot collect --split eval --episodes 10`: the evaluation split's configurations, so this scale is not
# independent of evaluation; re-measure on `--split heldout`, and for another EAR, embodiment or normalization.
METAWORLD_EAR_RMS = (1.09, 0.51, 0.48, 0.09)  # measured with the 96-token tiny prompt


def _head_reference(s: SizeName, **kw) -> ModelConfig:
    return _replace(_base(s), head_reference=HeadReferenceConfig(**kw))


PRESETS: dict[str, tuple[str, Callable[[SizeName], ModelConfig]]] = {
    "pi05": ("pi0.5 baseline: VLM + 300M action expert, adaRMS time conditioning", _pi05),
    "pi0": ("pi0: continuous state token, action+time MLP, 48-token prompt", _pi0),
    "acot_ear": ("pi0.5 + Explicit Action Reasoner (module ablation #1)", _acot_ear),
    "acot_iar": ("pi0.5 + Implicit Action Reasoner (module ablation #2)", _acot_iar),
    "acot": ("ACoT-VLA: EAR + IAR + AGP (module ablation #3, the paper's model)", _base),
    "acot_iar_query": ("IAR variant 'query': learnable queries on the original K/V", lambda s: _acot_iar(s, "query")),
    "acot_iar_attention_pooling": (
        "IAR variant 'attention pooling': the query is the mean of the keys",
        lambda s: _acot_iar(s, "attention_pooling"),
    ),
    "pi05_head600m": ("matched-parameter baseline #1 (appendix): a 600M head, 10 steps", _pi05_head600m),
    "pi05_head600m_20steps": (
        "matched-parameter and -denoising baseline #2 (appendix): a 600M head, 20 steps",
        lambda s: _pi05_head600m(s, steps=20),
    ),
    "acot_ear_5steps": ("EAR with 5+5 denoising steps (appendix #3, the budget of #1)", _acot_ear_5steps),
    "acot_residual": (
        "ACoT with this project's AGP (pre-norm residual blocks, frame-time RoPE) and masked IAR",
        lambda s: _residual(_base(s), s),
    ),
    "acot_ear_residual": ("EAR-only with this project's residual AGP", lambda s: _residual(_acot_ear(s), s)),
    "acot_iar_residual": (
        "IAR-only with this project's residual AGP, masked IAR",
        lambda s: _residual(_acot_iar(s), s),
    ),
    "acot_ref_sample": (
        "acot; half of each batch guides the head with the EAR's own 2-step no-grad sample, not the truth",
        lambda s: _head_reference(s, mode="ear_sample", fraction=0.5, sample_steps=2),
    ),
    "acot_ref_noise": (
        "acot; the head's reference is the truth plus noise of the EAR's measured error per dim (Meta-World)",
        lambda s: _head_reference(s, mode="noisy_truth", noise_std=METAWORLD_EAR_RMS),
    ),
    "acot_ref_onestep": (
        "acot; the head's reference is the EAR's detached one-step estimate x_t - t v of the training pass",
        lambda s: _head_reference(s, mode="ear_one_step"),
    ),
}


def make_config(name: str, size: SizeName = "tiny") -> ModelConfig:
    """The named preset at the given size."""
    if name not in PRESETS:
        raise ValueError(f"unknown model preset {name!r}; known presets: {', '.join(PRESETS)}")
    if size not in ("paper", "tiny"):
        raise ValueError(f"unknown size {size!r}: choose 'paper' or 'tiny'")
    return PRESETS[name][1](size)


def with_lora(cfg: ModelConfig, targets: str, rank: int | None = None) -> ModelConfig:
    """`cfg` with LoRA on `targets`, a comma-separated choice of "llm" (the VLM's Gemma) and "experts" (the head's
    action expert and the EAR's, when the model has one), e.g. "llm" or "llm,experts". Each target takes openpi's
    variant (llm: gemma_2b_lora, rank 16 alpha 16; experts: gemma_300m_lora, rank 32 alpha 32); `rank` overrides
    the rank of every chosen target and keeps the variant's alpha / rank (so the scaling stays 1). Targets not
    named keep what `cfg` has. An unknown or repeated target, an empty choice or a rank <= 0 is a ValueError."""
    chosen = [t.strip() for t in targets.split(",") if t.strip()]
    if not chosen:
        raise ValueError(f"LoRA targets {targets!r}: nothing to adapt; choose from {', '.join(LORA_TARGETS)} "
                         "(comma-separated, e.g. llm,experts)")  # fmt: skip
    unknown = [t for t in chosen if t not in LORA_TARGETS]
    if unknown:
        raise ValueError(f"LoRA targets {targets!r}: unknown {unknown}; choose from {', '.join(LORA_TARGETS)}")
    if len(set(chosen)) != len(chosen):
        raise ValueError(f"LoRA targets {targets!r}: a target is named twice")
    if rank is not None and (isinstance(rank, bool) or not isinstance(rank, int) or rank <= 0):
        raise ValueError(f"LoRA rank {rank!r} must be a positive integer")
    changes = {}
    for target, variant in (("llm", LORA_GEMMA_2B), ("experts", LORA_GEMMA_300M)):
        if target in chosen:
            lora = variant if rank is None else LoraConfig(rank, variant.alpha * rank / variant.rank)
            changes[f"lora_{target}"] = lora
    return dataclasses.replace(cfg, **changes)
