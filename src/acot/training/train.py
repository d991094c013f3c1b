"""The training loop: AdamW + grad clipping, warm-up + cosine schedule, EMA, atomic checkpoints, exact resume.

Determinism: the rows (acot.data.sampling), augmentation seeds, flow-matching noise and times of step k are pure
functions of (seed, k), so a run resumed from step k continues with exactly the batches and noise an
uninterrupted run would have used, and its loss curve matches.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import torch
import torch.distributed as dist
from tqdm import tqdm

from acot.checkpoints import check_state_fits, latest_checkpoint
from acot.config import ModelConfig, SizeName, make_config, with_lora
from acot.data.dataset import DataConfig, check_stats_meta, collate, default_stats_path, norm_mode_for
from acot.data.mixture import MixtureDataset
from acot.data.sampling import batch_sampler, step_generator
from acot.data.transforms import Normalizer
from acot.models import ACoTPolicy
from acot.models.flow import sample_time
from acot.models.weights import load_pretrained
from acot.training.checkpoint import load_training_state, save_checkpoint
from acot.training.distributed import Replicated, Sharded, init_distributed
from acot.training.memory import enable_gradient_checkpointing, store_frozen
from acot.training.metrics import MetricsLogger
from acot.types import ActionTargets


def recipe_model(name: str, size: SizeName = "tiny") -> ModelConfig:
    """The model preset NAME at SIZE as the official recipes train it: the VLM's Gemma LLM and its token embedding
    frozen for ACoT models (every official acot_* preset), trained for pi0.5 / pi0 (openpi's baselines). SigLIP, its
    projector and the experts always train. `acot train --model NAME` starts from this."""
    cfg = make_config(name, size)
    return dataclasses.replace(cfg, freeze_llm=cfg.uses_agp)


def override(cfg, changes: dict[str, object]):
    """CFG (a frozen dataclass) with the fields at dotted paths replaced, e.g. {"head.horizon": 30}: the same paths
    as the command line's `--model.head.horizon 30`. An unknown path is a ValueError naming it."""
    for path, value in changes.items():
        *parents, leaf = path.split(".")
        chain = [cfg]
        for name in parents:
            if not dataclasses.is_dataclass(chain[-1]) or not hasattr(chain[-1], name):
                raise ValueError(f"{type(cfg).__name__} has no field {path!r}")
            chain.append(getattr(chain[-1], name))
        if not dataclasses.is_dataclass(chain[-1]) or leaf not in {f.name for f in dataclasses.fields(chain[-1])}:
            raise ValueError(f"{type(cfg).__name__} has no field {path!r}")
        new = dataclasses.replace(chain[-1], **{leaf: value})
        for parent, name in zip(reversed(chain[:-1]), reversed(parents), strict=True):
            new = dataclasses.replace(parent, **{name: new})
        cfg = new
    return cfg


@dataclass(frozen=True)
class TrainConfig:
    # The model: a preset (`acot presets`) as the official recipe trains it (recipe_model), any field overridable,
    # e.g. `--model.head.horizon 30`, `--model.max-token-len 160` (a tiny LIBERO prompt with its state needs about
    # 160 tokens), `--model.freeze-llm` / `--model.no-freeze-llm`, `--model.no-freeze-llm-embedder`.
    model: ModelConfig = field(default_factory=lambda: recipe_model("acot", "tiny"))
    data: DataConfig = field(default_factory=DataConfig)
    norm_stats: str = ""  # "" = <dataset>/meta/acot_norm_stats.json (written by `acot stats`)
    out_dir: str = "runs/acot"
    steps: int = 1000
    batch_size: int = 32
    peak_lr: float = 5e-5
    warmup_steps: int = 100
    decay_steps: int = 1000
    final_lr: float = 5e-6
    weight_decay: float = 1e-10
    grad_clip: float = 1.0
    # EMA of the trainable weights (frozen ones are their own average); 0 = none: checkpoints' EMA file then holds
    # the weights themselves, and no EMA copy is kept in memory.
    ema_decay: float = 0.999
    # Micro-batches per step: each rank's share of the batch is cut into GRAD_ACCUM equal parts run one after the
    # other, their gradients summed (the loss is a per-sample mean, so the update is the whole batch's within fp32
    # rounding); activation memory is that of one part.
    grad_accum: int = 1
    # How frozen weights are stored: "auto" = bfloat16 on CUDA (whose bf16 autocast computes with them in bf16
    # anyway), float32 elsewhere; "bfloat16" on CPU runs the step under CPU bf16 autocast. Trainable weights,
    # their gradients and AdamW state stay float32.
    frozen_dtype: Literal["auto", "float32", "bfloat16"] = "auto"
    freeze_vision: bool = False  # freeze the SigLIP tower (its projector still trains)
    seed: int = 0  # model initialization, data order and augmentation
    save_every: int = 500  # steps between checkpoints
    keep_checkpoints: int = 3  # only the newest N checkpoints stay on disk (0: all)
    log_every: int = 10  # steps between metrics.jsonl lines
    num_workers: int = 0  # DataLoader worker processes (0: load in the training process)
    resume: bool = False  # continue from the newest checkpoint in the output folder
    device: str = "auto"  # auto = CUDA when available, else CPU; or a torch device string
    gradient_checkpointing: bool = False  # recompute layer activations in backward: less memory, ~30% slower
    fsdp: bool = False  # FSDP2 sharding under torchrun (the paper-size model); DDP otherwise
    # torch.compile of the prefix / SigLIP layers, the denoisers (per expert layer under FSDP2) and the IAR
    # (acot.models.compile); checkpoints are the same files as without it.
    compile: bool = False
    compile_backend: str = "inductor"  # "aot_eager" traces the same graphs without generating code (tests)
    tensorboard: bool = True  # event files under OUT_DIR/tensorboard
    wandb: bool = False  # Weights & Biases in offline mode (needs `pip install wandb`)
    # Pretrained start: a HF PaliGemma folder, a pi0.5 checkpoint (openpi PyTorch or LeRobot pi05 safetensors)
    # or an acot checkpoint; the EAR and the head both start from the pi0.5 expert. Ignored when resuming.
    init_from: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.model, ModelConfig):
            raise TypeError(f"TrainConfig.model must be a ModelConfig (e.g. recipe_model('acot')), got "
                            f"{type(self.model).__name__}")  # fmt: skip
        for name in ("steps", "batch_size", "decay_steps", "save_every", "log_every", "grad_accum"):
            if getattr(self, name) <= 0:
                raise ValueError(f"TrainConfig.{name} must be positive, got {getattr(self, name)}")
        if not 0 <= self.ema_decay < 1:
            raise ValueError(f"TrainConfig.ema_decay must be in [0, 1), got {self.ema_decay}")

    def to_json(self) -> dict:
        """The training settings as a checkpoint's config.json keeps them ("train"); the model is its own entry."""
        data = dataclasses.asdict(self)
        del data["model"]
        return data


def _paper(model: str, steps: int, use_state: bool, horizon: int = 0, train_llm_embedder: bool = False) -> TrainConfig:
    """The paper's recipe (Sec. 4.1): peak 5e-5, 10K warm-up, EMA 0.999, global batch 128, bf16 on GPUs."""
    m = recipe_model(model, "paper")
    if horizon:
        m = override(m, {"head.horizon": horizon, "reference.horizon": horizon})
    if train_llm_embedder:
        m = override(m, {"freeze_llm_embedder": False})
    return TrainConfig(model=m, steps=steps, batch_size=128, warmup_steps=10_000, decay_steps=10_000, final_lr=5e-5,
                       data=DataConfig(use_state=use_state), num_workers=8)  # fmt: skip


def _tiny(model: str) -> TrainConfig:
    return TrainConfig(model=recipe_model(model, "tiny"), steps=2000, batch_size=32, peak_lr=5e-4, warmup_steps=100,
                       decay_steps=2000, final_lr=5e-5, save_every=500)  # fmt: skip


# The paper's appendix Table "training details", plus the CPU preset of the project's default benchmark; each a
# function of the model preset (`acot train PRESET --model NAME`).
TRAIN_PRESETS: dict[str, tuple[str, Callable[[str], TrainConfig]]] = {
    "libero": ("LIBERO: delta EEF, H=10, no state, 40k steps", lambda m: _paper(m, 40_000, use_state=False)),
    "libero_plus": ("LIBERO-Plus: 100k steps", lambda m: _paper(m, 100_000, use_state=False)),
    "vlabench": ("VLABench: absolute EEF with state, the token embedding trained",
                 lambda m: _paper(m, 60_000, use_state=True, train_llm_embedder=True)),
    # Real robots (official acot_go1_* / acot_agilex_*): head and reference both 30 steps (shifts 1 and 2).
    "agibot_g1": ("AgiBot G1: absolute joints, 22-DoF, head and reference 30 steps",
                  lambda m: _paper(m, 50_000, use_state=True, horizon=30)),
    "agilex": ("AgileX: absolute joints, 14-DoF, head and reference 30 steps",
               lambda m: _paper(m, 50_000, use_state=True, horizon=30)),
    "tiny": ("the tiny size on two CPU cores (the quickstart's budget)", _tiny),
}  # fmt: skip


def train_preset(name: str, model: str = "acot", lora: str = "", lora_rank: int | None = None) -> TrainConfig:
    """The train preset NAME (TRAIN_PRESETS) for the model preset MODEL; with LORA ("llm", "experts" or
    "llm,experts"), LoRA fine-tuning as openpi's low-memory configs do it: openpi's variants on those stacks
    (acot.config.with_lora, LORA_RANK overriding their rank), each adapted stack's own weights frozen, no EMA."""
    if name not in TRAIN_PRESETS:
        raise ValueError(f"unknown train preset {name!r}; known: {', '.join(TRAIN_PRESETS)}")
    cfg = TRAIN_PRESETS[name][1](model)
    if lora:
        cfg = dataclasses.replace(cfg, model=with_lora(cfg.model, lora, lora_rank), ema_decay=0.0)
    elif lora_rank is not None:
        raise ValueError("a LoRA rank without LoRA targets: add --lora llm (or llm,experts)")
    return cfg


# LIBERO's actions in the LeRobot-format LIBERO dataset are already deltas, so its delta mask stays empty; set
# `--data.delta-mask` for datasets that store absolute EEF poses.


def lr_lambda(cfg: TrainConfig):
    """Linear warm-up to peak, cosine decay to final_lr over decay_steps, then constant (openpi's schedule)."""

    def fn(step: int) -> float:
        if step < cfg.warmup_steps:
            return (step + 1) / (cfg.warmup_steps + 1)
        progress = min(1.0, (step - cfg.warmup_steps) / cfg.decay_steps)
        lr = cfg.final_lr + 0.5 * (cfg.peak_lr - cfg.final_lr) * (1 + math.cos(math.pi * progress))
        return lr / cfg.peak_lr

    return fn


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def frozen_dtype(cfg: TrainConfig, device: torch.device) -> torch.dtype:
    if cfg.frozen_dtype == "auto":
        return torch.bfloat16 if device.type == "cuda" else torch.float32
    return getattr(torch, cfg.frozen_dtype)


def micro_batches(obs, targets, tensors: list[torch.Tensor], parts: int):
    """The batch (and its per-sample noise / times) cut into PARTS equal slices along the batch dim."""
    if parts == 1:
        yield obs, targets, tensors
        return
    size = obs.batch_size // parts

    def cut(x, i):
        return None if x is None else x[i * size : (i + 1) * size]

    for i in range(parts):
        dims = targets.dim_mask
        yield (obs.map(lambda x, i=i: cut(x, i)),
               ActionTargets(cut(targets.actions, i), cut(targets.actions_valid, i), cut(targets.reference, i),
                             cut(targets.reference_valid, i), dims if dims is None or dims.ndim == 1 else cut(dims, i)),
               [cut(x, i) for x in tensors])  # fmt: skip


def build_policy(cfg: TrainConfig) -> ACoTPolicy:
    torch.manual_seed(cfg.seed)
    policy = ACoTPolicy(cfg.model)
    if cfg.freeze_vision:
        policy.backbone.paligemma.vision_tower.requires_grad_(False)
    return policy


def train(cfg: TrainConfig, progress: bool = True) -> dict:
    """Train; returns {"losses": [per-step loss], "checkpoint": last checkpoint path}.

    Under torchrun (WORLD_SIZE > 1) each rank takes its slice of every global batch (and of its noise and
    times), gradients are averaged by DDP, and rank 0 alone writes checkpoints and metrics.
    """
    clock = time.perf_counter()  # this session's training wall-clock, setup included
    rank, world = init_distributed()
    if cfg.batch_size % (world * cfg.grad_accum):
        raise ValueError(f"batch_size={cfg.batch_size} is not divisible by the {world} processes x grad_accum="
                         f"{cfg.grad_accum} micro-batches")  # fmt: skip
    device = _device(cfg.device)
    if device.type == "cuda" and world > 1:
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)
    stats_path = Path(cfg.norm_stats) if cfg.norm_stats else default_stats_path(cfg.data.root)
    loaded = Normalizer.load(stats_path)
    policy = build_policy(cfg).to(device)
    check_stats_meta(loaded, cfg.data, policy.cfg, str(stats_path))
    # The mode is a training setting (the file holds mean/std and quantiles); the checkpoint records it.
    normalizer = Normalizer(loaded.stats, norm_mode_for(cfg.data, policy.cfg), loaded.meta)
    dataset = MixtureDataset.build(cfg.data, policy.cfg, normalizer, train=True)
    out_dir = Path(cfg.out_dir)
    resume_from = None
    if cfg.resume:
        resume_from = latest_checkpoint(out_dir)
        if resume_from is None:
            raise FileNotFoundError(f"--resume: no checkpoint in {out_dir}")
    elif latest_checkpoint(out_dir) is not None:
        raise FileExistsError(f"{out_dir} already holds checkpoints: pass --resume or choose a new --out-dir")
    if cfg.init_from and resume_from is None:
        report = load_pretrained(policy, cfg.init_from)
        if rank == 0:
            out_dir.mkdir(parents=True, exist_ok=True)
            (out_dir / "init_report.json").write_text(json.dumps(report.to_json(), indent=2))
            print(report.summary())
    if cfg.gradient_checkpointing:
        enable_gradient_checkpointing(policy)
    if cfg.compile:  # after checkpointing (traced inside each region), before DDP / FSDP2 wrap the policy
        from acot.models.compile import compile_for_training

        compile_for_training(policy, per_layer=cfg.fsdp, backend=cfg.compile_backend)
    stored = frozen_dtype(cfg, device)
    if stored != torch.float32:
        store_frozen(policy, stored)
    layout = (Sharded(policy, device, world, mixed_bf16=device.type == "cuda") if cfg.fsdp
              else Replicated(policy, device, world))  # fmt: skip
    params = [p for p in policy.parameters() if p.requires_grad]
    decay = [p for p in params if p.ndim >= 2]
    no_decay = [p for p in params if p.ndim < 2]
    optimizer = torch.optim.AdamW(
        [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
        lr=cfg.peak_lr,
        betas=(0.9, 0.95),
        eps=1e-8,
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda(cfg))
    # The EMA follows what training changes: trainable parameters and buffers (a frozen weight is its own average,
    # so its EMA is read from the model when a checkpoint is written).
    frozen = {n for n, p in policy.named_parameters() if not p.requires_grad}
    tracked = [] if cfg.ema_decay == 0 else [k for k in policy.state_dict() if k not in frozen]
    state = policy.state_dict()
    ema = {k: state[k].detach().clone() for k in tracked}
    start, before_s = 0, 0.0  # before_s: the wall-clock of the sessions before this one (None: not recorded)
    if resume_from is not None:
        state = load_training_state(resume_from)
        check_state_fits(policy.state_dict(), state["model"], str(resume_from / "model.safetensors"))
        ema = {k: v for k, v in layout.load(state, optimizer).items() if k in ema}
        scheduler.load_state_dict(state["scheduler"])
        start, before_s = state["step"], state["train_s"]
    config_json = {"model": policy.cfg.to_dict(), "train": cfg.to_json(), "inputs": dataset.inputs_spec()}
    out_dir.mkdir(parents=True, exist_ok=True)
    local = cfg.batch_size // world
    mine = slice(rank * local, (rank + 1) * local)
    loader = torch.utils.data.DataLoader(
        dataset,
        batch_sampler=batch_sampler(dataset.sizes, cfg.data.weights, cfg.batch_size, cfg.seed, start, cfg.steps, mine),
        collate_fn=collate,
        num_workers=cfg.num_workers,
        persistent_workers=cfg.num_workers > 0,
    )
    forward = layout.forward
    metrics = MetricsLogger(out_dir, cfg.tensorboard, cfg.wandb, config_json, start) if rank == 0 else None
    losses, last = [], None
    if device.type == "cuda" or stored == torch.bfloat16:
        autocast = torch.autocast(device.type, dtype=torch.bfloat16)
    else:
        autocast = contextlib.nullcontext()
    bar = tqdm(total=cfg.steps, initial=start, disable=not progress or rank > 0, desc="train", dynamic_ncols=True)
    m = policy.cfg
    tick, seen = time.perf_counter(), 0
    policy.train()
    for step, (obs, targets) in enumerate(loader, start=start):
        obs, targets = obs.to(device), targets.to(device)
        g = step_generator(cfg.seed + 1, step)  # noise and times of the global batch; this rank takes its slice
        t = sample_time(cfg.batch_size, generator=g)[mine].to(device)
        noise = torch.randn(cfg.batch_size, m.head.horizon, m.action_dim, generator=g)[mine].to(device)
        ref_noise = torch.randn(cfg.batch_size, m.reference.horizon, m.action_dim, generator=g)[mine].to(device)
        optimizer.zero_grad(set_to_none=True)
        logged = torch.zeros(3, device=device)
        for i, (o, tg, (n, rn, tt)) in enumerate(micro_batches(obs, targets, [noise, ref_noise, t], cfg.grad_accum)):
            last_part = i == cfg.grad_accum - 1
            # DDP all-reduces once per step, in the last micro-batch's backward.
            sync = contextlib.nullcontext() if last_part or not hasattr(forward, "no_sync") else forward.no_sync()
            with sync:
                with autocast:
                    out = forward(o, tg, noise=n, ref_noise=rn, time=tt)
                (out["loss"] / cfg.grad_accum if cfg.grad_accum > 1 else out["loss"]).backward()
            logged += torch.stack([out["loss"], out["loss_head"], out["loss_ref"]]).detach().float() / cfg.grad_accum
        grad_norm = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        if hasattr(grad_norm, "full_tensor"):  # FSDP2: the norm is a DTensor over the shards
            grad_norm = grad_norm.full_tensor()
        grad_norm = float(grad_norm)
        optimizer.step()
        scheduler.step()
        with torch.no_grad():
            current = policy.state_dict()
            for k in tracked:
                if current[k].dtype.is_floating_point:
                    ema[k].lerp_(current[k], 1 - cfg.ema_decay)
                else:
                    ema[k].copy_(current[k])
        if world > 1:
            dist.all_reduce(logged)
            logged /= world
        loss, loss_head, loss_ref = logged.tolist()
        losses.append(loss)
        seen += local
        done = step + 1
        if metrics is not None and (done % cfg.log_every == 0 or done == cfg.steps):
            rate = seen * world / (time.perf_counter() - tick)
            tick, seen = time.perf_counter(), 0
            row = {
                "step": done,
                "loss": loss,
                "loss_head": loss_head,
                "loss_ref": loss_ref,
                "lr": scheduler.get_last_lr()[0],
                "grad_norm": grad_norm,
                "samples_per_s": rate,
            }
            metrics.log(row)
            bar.set_postfix(loss=f"{loss:.4f}", lr=f"{row['lr']:.2e}", sps=f"{rate:.1f}")
        bar.update(1)
        if done % cfg.save_every == 0 or done == cfg.steps:
            # Gathering the full state is collective under FSDP2: every rank takes part, rank 0 writes.
            model_state, ema_state = layout.model_state(), layout.full(ema)
            ema_state = {k: ema_state.get(k, v) for k, v in model_state.items()} if rank == 0 else {}
            opt_state = layout.optimizer_state(optimizer)
            if rank == 0:
                train_s = None if before_s is None else before_s + time.perf_counter() - clock
                last = save_checkpoint(out_dir, done, model_state, ema_state, opt_state, scheduler.state_dict(),
                                       config_json, normalizer.to_json(), keep=cfg.keep_checkpoints,
                                       train_s=train_s)  # fmt: skip
    bar.close()
    if metrics is not None:
        metrics.close()
    if world > 1:
        dist.barrier()
    return {"losses": losses, "checkpoint": last}
