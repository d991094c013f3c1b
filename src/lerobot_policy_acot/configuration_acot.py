"""`ACoTConfig`: the LeRobot policy config of type "acot" (`lerobot-train --policy.type=acot`).

The model is one of this project's presets (`preset`: acot, pi05, acot_ear, acot_iar, the IAR variants, the
matched baselines, the residual variants; `acot presets`) at a size (`size`: tiny or paper), with the horizon
overrides of `acot train`. The data options are the ones `acot train` has (cameras, state, prompt style,
augmentation, steps past an episode end); LeRobot supplies the batches, the normalization (its processors, with
the statistics of the dataset), the optimizer loop, checkpoints and logging.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig, CosineDecayWithWarmupSchedulerConfig
from lerobot.utils.constants import ACTION, OBS_STATE

from acot.config import PRESETS, ModelConfig
from acot.data.transforms import AUGMENT_STYLES, PROMPT_STYLES, check_choice, style_name
from acot.training.from_lerobot import model_config_of


def _norm_mode(model: ModelConfig) -> NormalizationMode:
    """As `acot train` (data.norm_mode_for): z-score for ACoT models (the official code), quantiles for pi0.5,
    z-score for pi0 (openpi)."""
    if model.uses_agp or model.time_conditioning != "adarms":
        return NormalizationMode.MEAN_STD
    return NormalizationMode.QUANTILES


@PreTrainedConfig.register_subclass("acot")
@dataclass
class ACoTConfig(PreTrainedConfig):
    # ---- the model: a preset of `acot presets` at a size, as `acot train PRESET --model M`
    preset: str = "acot"
    size: str = "tiny"
    head_horizon: int = 0  # 0 = the preset's (10)
    ref_horizon: int = 0  # 0 = the preset's EAR reference horizon (15)
    ref_shift: int = 0  # 0 = the preset's EAR reference shift (2)
    # None = the official recipe: the LLM is frozen for ACoT models, trained for pi0.5 / pi0.
    freeze_llm: bool | None = None
    train_llm_embedder: bool = False
    freeze_vision: bool = False
    # ---- inference: chunk size is the head horizon; `n_action_steps` of each chunk run before the next query
    n_action_steps: int = 5  # the replanning interval of `acot eval`
    num_steps: int = 0  # Euler steps of the head, 0 = the preset's
    ref_num_steps: int = 0  # Euler steps of the EAR, 0 = the preset's
    # ---- data, as `acot train --data.*`
    # model camera -> batch key (e.g. {"base_0_rgb": "observation.images.top"}); empty = the input image features
    # in order onto the model's cameras; model cameras left over are fed as masked-out black images.
    cameras: dict[str, str] = field(default_factory=dict)
    use_state: bool = True
    tokenizer: str = ""  # a local folder with tokenizer.json; "" = the offline byte tokenizer
    prompt_style: str = "openpi"
    augment: bool = True
    augment_style: str = "openpi"
    # Chunk steps past an episode end (LeRobot repeats the last frame and flags them in `action_is_pad`):
    # "repeat" supervises them (the official code), "mask" leaves them out of the loss and the attention.
    pad_steps: str = "repeat"
    # None = per preset (see _norm_mode); the statistics come from the dataset through LeRobot's processors.
    normalization_mapping: dict[str, NormalizationMode] | None = None
    # ---- optimizer and schedule: the `acot train tiny` recipe (AdamW betas 0.9/0.95, warm-up + cosine)
    optimizer_lr: float = 5e-4
    optimizer_betas: tuple[float, float] = (0.9, 0.95)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 1e-10
    optimizer_grad_clip_norm: float = 1.0
    scheduler_warmup_steps: int = 100
    scheduler_decay_steps: int = 2000
    scheduler_decay_lr: float = 5e-5

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.preset not in PRESETS:
            raise ValueError(f"ACoTConfig.preset={self.preset!r}: choose one of {', '.join(PRESETS)}")
        check_choice("ACoTConfig.size", self.size, ("tiny", "paper"))
        self.prompt_style = style_name("prompt", self.prompt_style)
        self.augment_style = style_name("augment", self.augment_style)
        check_choice("ACoTConfig.prompt_style", self.prompt_style, PROMPT_STYLES)
        check_choice("ACoTConfig.augment_style", self.augment_style, AUGMENT_STYLES)
        check_choice("ACoTConfig.pad_steps", self.pad_steps, ("repeat", "mask"))
        model = self.model_config()  # validates the horizon overrides
        if not 0 < self.n_action_steps <= model.head.horizon:
            raise ValueError(
                f"ACoTConfig.n_action_steps={self.n_action_steps} must be in [1, chunk_size={model.head.horizon}]"
            )
        bad = sorted(set(self.cameras) - set(model.image_keys))
        if bad:
            raise ValueError(f"ACoTConfig.cameras names model cameras {bad}; the model's are {list(model.image_keys)}")
        if self.normalization_mapping is None:
            mode = _norm_mode(model)
            self.normalization_mapping = {
                FeatureType.VISUAL.value: NormalizationMode.IDENTITY,
                FeatureType.STATE.value: mode,
                FeatureType.ACTION.value: mode,
            }

    # ------------------------------------------------------------------------------------------------ the model
    def model_config(self) -> ModelConfig:
        """The ModelConfig this policy builds, exactly as `acot train` derives it from the same options."""
        return model_config_of(vars(self))

    @property
    def chunk_size(self) -> int:
        return self.model_config().head.horizon

    @property
    def action_span(self) -> int:
        """Frames of future actions one sample needs: the head chunk and, with the EAR, the reference chunk are
        both cut from them (every `shift` frames)."""
        m = self.model_config()
        spans = [(m.head.horizon - 1) * m.head.shift + 1]
        if m.use_ear:
            spans.append((m.reference.horizon - 1) * m.reference.shift + 1)
        return max(spans)

    def camera_map(self) -> dict[str, str]:
        """Model camera -> batch key."""
        if self.cameras:
            return dict(self.cameras)
        keys = list(self.image_features)
        model_keys = self.model_config().image_keys
        n = min(len(keys), len(model_keys))
        return dict(zip(model_keys[:n], keys[:n], strict=True))

    def validate_features(self) -> None:
        m = self.model_config()
        if not self.image_features:
            raise ValueError("the acot policy needs at least one image feature (observation.images.*)")
        missing = sorted(set(self.camera_map().values()) - set(self.image_features))
        if missing:
            raise ValueError(f"ACoTConfig.cameras names {missing}, not image features ({sorted(self.image_features)})")
        if self.action_feature is None:
            raise ValueError(f"the acot policy needs {ACTION!r} in its output features")
        if self.action_feature.shape[-1] > m.action_dim:
            raise ValueError(f"{ACTION!r} has {self.action_feature.shape[-1]} dims, the model only {m.action_dim}")
        state = self.input_features.get(OBS_STATE)
        if self.use_state and state is None:
            raise ValueError(f"use_state=True but there is no {OBS_STATE!r} feature; set --policy.use_state=false")
        if self.use_state and state.shape[-1] > m.state_dim:
            raise ValueError(f"{OBS_STATE!r} has {state.shape[-1]} dims, the model only {m.state_dim}")

    # ------------------------------------------------------------------------------------------------ LeRobot
    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> CosineDecayWithWarmupSchedulerConfig:
        return CosineDecayWithWarmupSchedulerConfig(
            peak_lr=self.optimizer_lr,
            decay_lr=self.scheduler_decay_lr,
            num_warmup_steps=self.scheduler_warmup_steps,
            num_decay_steps=self.scheduler_decay_steps,
        )

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.action_span))

    @property
    def reward_delta_indices(self) -> None:
        return None
