"""`ACoTPolicy`: this project's model (acot.models.ACoTPolicy, as `self.model`) behind LeRobot's policy interface.

    forward(batch)              -> (loss, {"loss_head", "loss_ref"})            lerobot-train
    predict_action_chunk(batch) -> "b chunk_size a" normalized actions         (the postprocessor un-normalizes);
                                   with LeRobot's RTC arguments (inference_delay, prev_chunk_left_over and
                                   optionally execution_horizon) and `config.rtc_config` set, guided RTC
    select_action(batch)        -> "b a": the next action of LeRobot's action queue, refilled with the first
                                   n_action_steps of a new chunk whenever it runs empty (lerobot-eval)
    last_coarse_actions         -> "b t_ref a": the EAR's reference of the latest chunk (None without EAR),
                                   normalized as the actions are, so `postprocessor(policy.last_coarse_actions)`
                                   shows it in the dataset's action space

Batches arrive from LeRobot's preprocessor: camera images "b c h w" in [0, 1] (or uint8), the state and actions
already normalized by its NormalizerProcessorStep with the dataset statistics, and the task strings. Each sample
becomes an acot frame (images back to uint8 "h w c", the normalized state, the task as the prompt) and runs
through the model steps of acot's InputTransform (acot.data.steps: Images, in training Augment as openpi does,
Prompt with the discretized normalized state for pi0.5-style models, PadState); LeRobot's processors stand in for
Validate and Normalize. The head chunk and the EAR reference are both cut from the one window of future actions
LeRobot loads (`action_delta_indices`).
"""

from __future__ import annotations

from collections import deque

import numpy as np
import torch
import torch.nn.functional as F
from lerobot.policies import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor

from acot.data.pipeline import collate_observations, make_tokenizer, model_steps
from acot.data.steps import Augment, Compose
from acot.models import ACoTPolicy as ACoTModel
from acot.models.rtc import from_lerobot
from acot.types import ActionTargets, Observation

from .configuration_acot import ACoTConfig


class ACoTPolicy(PreTrainedPolicy):
    config_class = ACoTConfig
    name = "acot"

    def __init__(self, config: ACoTConfig, dataset_stats: dict | None = None, **kwargs):
        """dataset_stats / dataset_meta (passed by LeRobot's make_policy) are not used: the processors normalize."""
        super().__init__(config)
        config.validate_features()
        # The resolved camera map is written into the config, so the saved config.json names it explicitly.
        config.cameras = config.camera_map()
        self.config = config
        self.model_cfg = config.model_config()
        self.model = ACoTModel(self.model_cfg)
        if config.freeze_vision:
            self.model.backbone.paligemma.vision_tower.requires_grad_(False)
        self.tokenizer = make_tokenizer(config.tokenizer)
        state_key = OBS_STATE if config.use_state else None
        self.images, self.prompt, self.pad_state = model_steps(self.model_cfg, config.cameras, state_key,
                                                               self.tokenizer, config.prompt_style)  # fmt: skip
        self.action_dim = config.action_feature.shape[-1]
        self.last_coarse_actions: Tensor | None = None
        self.reset()

    @classmethod
    def _load_as_safetensor(cls, model, model_file: str, map_location: str, strict: bool):
        # LeRobot loads non-strictly by default (a missing tensor would stay random); acot checkpoints never do.
        return super()._load_as_safetensor(model, model_file, map_location, strict=True)

    def reset(self) -> None:
        self._action_queue: deque[Tensor] = deque(maxlen=self.config.n_action_steps)

    def get_optim_params(self) -> list[dict]:
        """As `acot train`: weight decay on matrices only; frozen parameters (the LLM of ACoT models) left out."""
        params = [p for p in self.parameters() if p.requires_grad]
        return [{"params": [p for p in params if p.ndim >= 2]},
                {"params": [p for p in params if p.ndim < 2], "weight_decay": 0.0}]  # fmt: skip

    # ------------------------------------------------------------------------------------------------ inputs
    def _image(self, x: Tensor, camera: str) -> np.ndarray:
        """One "c h w" camera image (float in [0, 1] or uint8) -> uint8 "h w c", as an acot frame holds it."""
        if x.ndim != 3 or x.shape[0] != 3:
            key = self.config.cameras[camera]
            raise ValueError(f"camera {key!r}: expected a (3, h, w) image, got {tuple(x.shape)}")
        u8 = x if x.dtype == torch.uint8 else (x.float() * 255).round().clamp(0, 255).to(torch.uint8)
        return u8.permute(1, 2, 0).cpu().numpy()

    def _tasks(self, batch: dict, b: int) -> list[str]:
        tasks = batch.get("task")
        if tasks is None:
            raise KeyError("the batch has no 'task' (the instruction each sample's prompt is built from)")
        tasks = [tasks] * b if isinstance(tasks, str) else list(tasks)
        if len(tasks) != b or not all(isinstance(t, str) for t in tasks):
            raise ValueError(f"'task' must be {b} strings, got {tasks!r}")
        return tasks

    def frames(self, batch: dict) -> list[dict]:
        """A LeRobot batch (after the preprocessor) -> one acot frame per sample: camera key -> uint8 "h w c", the
        normalized state "d" (float64), "prompt" -> the task."""
        cams = self.config.cameras
        missing = [k for k in [*cams.values(), *([OBS_STATE] if self.config.use_state else [])] if k not in batch]
        if missing:
            raise KeyError(f"the batch lacks {missing} (the policy reads {sorted(cams.values())} and the state)")
        b = batch[next(iter(cams.values()))].shape[0]
        frames = [{"prompt": task} for task in self._tasks(batch, b)]
        for camera, key in cams.items():
            for i, frame in enumerate(frames):
                frame[key] = self._image(batch[key][i], camera)
        if self.config.use_state:
            raw = batch[OBS_STATE]
            if raw.ndim != 2 or raw.shape[0] != b:
                raise ValueError(f"{OBS_STATE!r} must be 'b d', got {tuple(raw.shape)}")
            for frame, state in zip(frames, raw.detach().double().cpu().numpy(), strict=True):
                frame[OBS_STATE] = state
        return frames

    def observation(self, batch: dict, train: bool = False) -> Observation:
        """A LeRobot batch (after the preprocessor) -> the model's Observation; augmented when `train`."""
        frames = self.frames(batch)
        augmenting = train and self.config.augment
        # Per camera, per sample seeds from the global RNG (camera by camera, as ACoTDataset draws its own).
        cameras = [c for c in self.model_cfg.image_keys if c in self.config.cameras]
        seeds = {c: [int(torch.randint(0, 2**31, ())) for _ in frames] for c in cameras} if augmenting else {}
        samples = []
        for i, frame in enumerate(frames):
            augment = ()
            if augmenting:
                generators = {c: torch.Generator().manual_seed(seeds[c][i]) for c in cameras}
                augment = (Augment(self.config.augment_style, generators),)
            samples.append(Compose((self.images, *augment, self.prompt, self.pad_state))(frame))
        device = next(self.parameters()).device
        return collate_observations(samples).to(device)

    def targets(self, batch: dict) -> ActionTargets:
        """The head chunk (H steps every s frames) and the EAR reference (H_ref every s_ref) from the batch's one
        window of normalized future actions "b span a", zero-padded to the model's action dim."""
        m = self.model_cfg
        actions = batch[ACTION]
        span = self.config.action_span
        if actions.ndim != 3 or actions.shape[1] < span:
            raise ValueError(f"{ACTION!r} must be 'b t a' with t >= {span} (action_delta_indices), "
                             f"got {tuple(actions.shape)}")  # fmt: skip
        pad = batch.get(f"{ACTION}_is_pad")
        if pad is None:
            pad = torch.zeros(actions.shape[:2], dtype=torch.bool, device=actions.device)

        def cut(horizon: int, shift: int) -> tuple[Tensor, Tensor]:
            steps = slice(0, (horizon - 1) * shift + 1, shift)
            chunk = actions[:, steps].float()
            # "repeat": LeRobot's repeated last frames are targets (the official code); "mask": they are not.
            valid = torch.ones_like(pad[:, steps]) if self.config.pad_steps == "repeat" else ~pad[:, steps]
            return F.pad(chunk, (0, m.action_dim - chunk.shape[-1])), valid

        head, head_valid = cut(m.head.horizon, m.head.shift)
        ref, ref_valid = cut(m.reference.horizon, m.reference.shift)
        return ActionTargets(head, head_valid, ref, ref_valid, dim_mask=None)

    # ------------------------------------------------------------------------------------------------ training
    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        if reduction != "mean":
            raise ValueError(f"the acot policy's loss is a batch mean; reduction={reduction!r} is not supported")
        out = self.model.compute_loss(self.observation(batch, train=self.training), self.targets(batch))
        return out["loss"], {"loss_head": out["loss_head"].item(), "loss_ref": out["loss_ref"].item()}

    # ------------------------------------------------------------------------------------------------ inference
    @torch.no_grad()
    def predict_action_chunk(
        self, batch: dict[str, Tensor], noise: Tensor | None = None, ref_noise: Tensor | None = None, **kwargs
    ) -> Tensor:
        """-> "b chunk_size a" normalized actions. noise "b H a_model" / ref_noise "b H_ref a_model": the flow
        starts (as CheckpointPolicy draws them: head first, then reference); sampled when None. kwargs: LeRobot's
        RTC arguments (prev_chunk_left_over normalized, as this method returns chunks; acot.models.rtc.from_lerobot)."""
        self.eval()
        obs = self.observation(batch)
        device = obs.tokens.device
        prev = kwargs.get("prev_chunk_left_over")
        rtc = from_lerobot(None if prev is None else prev.to(device), kwargs.get("inference_delay"),
                           kwargs.get("execution_horizon"), getattr(self.config, "rtc_config", None),
                           (self.model_cfg.head.shift, self.model_cfg.reference.shift))  # fmt: skip
        out = self.model.sample_actions(
            obs,
            noise=None if noise is None else noise.to(device),
            ref_noise=None if ref_noise is None else ref_noise.to(device),
            num_steps=self.config.num_steps or None,
            ref_num_steps=self.config.ref_num_steps or None,
            rtc=rtc,
        )
        coarse = out.get("coarse_actions")
        self.last_coarse_actions = None if coarse is None else coarse[..., : self.action_dim]
        return out["actions"][..., : self.action_dim]

    def supports_rtc(self) -> bool:
        return True

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """The next action "b a"; a new chunk is predicted when the queue of n_action_steps runs empty."""
        self.eval()
        if not self._action_queue:
            chunk = self.predict_action_chunk(batch, **kwargs)[:, : self.config.n_action_steps]
            self._action_queue.extend(chunk.transpose(0, 1))  # the queue holds "b a" per step
        return self._action_queue.popleft()
