"""Memory options that wrap a built policy instead of branching inside its forward: gradient checkpointing and
FSDP2 sharding. Neither changes a parameter name, so checkpoints load the same with or without them.

And what a setting costs (`estimate_memory`, `acot bench memory`): bytes of weights, gradients, optimizer state,
EMA, FSDP2's gathered parameters and activations, at any size without allocating anything. The static parts are
counted from the parameters; the activations by running one training step (or one `sample_actions`) on the meta
device and following every tensor storage created, from its op to its release, so the peak is that of this
code's own graph (what autograd saves, the temporaries, the gradients as backward creates them).
Two emulations make the meta run behave as a GPU run would: bf16 autocast (linear / conv / matmul / einsum /
attention inputs cast to bf16, creating the copies autocast creates) and a fused attention kernel
(flash / memory-efficient: output and log-sum-exp saved, not the probabilities; the meta device would otherwise
decompose attention into the math path). `math_attention_extra` is what the math kernel would add.
Checked against the measured peak of a CPU step at the tiny size (tests/training/test_memory.py).
"""

from __future__ import annotations

import functools
import weakref
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.checkpoint import checkpoint

from acot.compat import enable_vision_checkpointing
from acot.models import ACoTPolicy


def enable_gradient_checkpointing(policy: ACoTPolicy) -> int:
    """Recompute each transformer layer's activations in the backward pass (the VLM prefix layers, the SigLIP
    encoder, every layer of the EAR and head experts). -> the number of expert layers wrapped."""
    enable_vision_checkpointing(policy.backbone.paligemma.vision_tower)
    layers = [*policy.backbone.language_model.layers, *policy.expert_layers()]
    for layer in layers:
        # An instance attribute shadows the class's forward; nn.Module.__call__ then runs the checkpoint.
        layer.forward = functools.partial(checkpoint, layer.forward, use_reentrant=False)
    wrapped = len(layers) - len(policy.backbone.language_model.layers)
    return wrapped


def shard_fsdp2(root: torch.nn.Module, policy: ACoTPolicy, mesh=None, mixed_bf16: bool = False) -> torch.nn.Module:
    """FSDP2 (`fully_shard`): one unit per transformer layer (VLM, SigLIP, both experts); `root` (the module
    whose forward the loop calls, holding `policy`) owns the rest: IAR, AGP, projections, embeddings.

    Each rank then holds 1/world of the parameters, gradients and optimizer state, which is what lets the
    3.8B paper-size model train with AdamW on 80 GB GPUs. Call after moving the policy to its device and
    before building the optimizer.
    """
    from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard

    kw = {"mesh": mesh}
    if mixed_bf16:
        kw["mp_policy"] = MixedPrecisionPolicy(param_dtype=torch.bfloat16, reduce_dtype=torch.float32)
    for unit in policy.transformer_layers():
        fully_shard(unit, **kw)
    fully_shard(root, **kw)
    return root


# ------------------------------------------------------------------------------------------------ estimates
GiB = 2**30


@dataclass(frozen=True)
class MemorySetting:
    """One way of running a policy; every byte count of its estimate is per GPU."""

    name: str
    description: str
    batch: int  # global batch
    world: int = 1  # GPUs (the batch is split over them)
    train: bool = True
    fsdp: bool = False  # FSDP2 with bf16 compute (train.py --fsdp on CUDA); else one GPU / DDP with bf16 autocast
    freeze_llm: bool = False
    lora: str = ""  # LoRA targets as `acot train --lora` takes them (openpi's ranks); "" = none
    grad_accum: int = 1  # micro-batches per step (`--grad-accum`): the step's activations are one micro-batch's
    frozen_bf16: bool = False  # frozen weights stored in bf16 (`--frozen-dtype`, the default on CUDA)
    ema: bool = True  # train.py keeps an fp32 EMA of the trainable weights
    autocast: bool = True  # fp32 weights under bf16 autocast (train.py on CUDA); False: fp32 throughout (CPU)
    dtype: torch.dtype = torch.bfloat16  # inference weights and activations
    goal_gib: float | None = None  # the budget this setting must fit in

    @property
    def local_batch(self) -> int:
        return self.batch // self.world

    @property
    def micro_batch(self) -> int:
        return self.local_batch // self.grad_accum


GPU_80GB = 78.0  # GiB an 80 GB card leaves to tensors (what the device tool reports for an H100; context aside)
GPU_24GB = 22.0  # GiB a 24 GB card (RTX 4090, L4, A10) leaves to tensors after the CUDA context and allocator slack
SETTINGS: dict[str, MemorySetting] = {
    s.name: s
    for s in (
        MemorySetting("inference_bf16", "bf16 inference, batch 1", batch=1, train=False, goal_gib=9.0),
        MemorySetting("frozen_llm_b32", "fine-tuning with the LLM frozen, batch 32, one GPU", batch=32,
                      freeze_llm=True, goal_gib=GPU_80GB),
        MemorySetting("full_b128_fsdp8", "full fine-tuning, batch 128 on 8 GPUs, FSDP2 (per GPU)", batch=128,
                      world=8, fsdp=True, goal_gib=GPU_80GB),
        MemorySetting("lora_b32_24gb", "LoRA on the LLM and experts (openpi's ranks), frozen weights in bf16, no EMA, "
                      "batch 32 as 8 micro-batches of 4, one 24 GB GPU", batch=32, lora="llm,experts", grad_accum=8,
                      frozen_bf16=True, ema=False, goal_gib=GPU_24GB),
        MemorySetting("lora_llm_b32_24gb", "LoRA on the LLM (openpi's rank), frozen weights in bf16, no EMA, batch 32 "
                      "as 8 micro-batches of 4, one 24 GB GPU", batch=32, lora="llm", grad_accum=8, frozen_bf16=True,
                      ema=False, goal_gib=GPU_24GB),
    )
}  # fmt: skip


@dataclass(frozen=True)
class MemoryEstimate:
    """Bytes per GPU. `peak` is the live bytes the step itself creates at its highest point (activations saved for
    backward, temporaries, and the gradients that exist by then); `activations` is that peak less those gradients.
    Total = weights + optimizer + EMA + gathered + sharded gradients (FSDP2) + peak: gradients and activations
    are counted at the same moment, so the columns do not simply add up."""

    preset: str
    setting: str
    weights: int
    gradients: int  # after backward (fp32; FSDP2: this GPU's shard)
    optimizer: int  # AdamW's two moments, fp32
    ema: int
    gathered: int  # FSDP2: parameters all-gathered in bf16 (the root's for the whole step, two layer units)
    peak: int
    activations: int
    peak_ckpt: int | None  # the same with gradient checkpointing (None for inference)
    activations_ckpt: int | None
    math_attention_extra: int  # what saving attention probabilities (the math SDPA kernel) would add

    fsdp: bool = False  # gradients are sharded and persist beside the step's peak (not part of it)
    # Gradient accumulation: every gradient exists from the first micro-batch on, beside each micro-batch's
    # activations (the step's peak is then the gradients plus one micro-batch's activations).
    accumulated: bool = False
    micro_batch: int = 0  # the batch one forward sees (0: not a training setting)

    def total(self, checkpointing: bool = False) -> int:
        peak = self.peak_ckpt if checkpointing and self.peak_ckpt is not None else self.peak
        static = self.weights + self.optimizer + self.ema + self.gathered
        if self.accumulated:
            acts = self.activations_ckpt if checkpointing and self.activations_ckpt is not None else self.activations
            return static + self.gradients + acts
        return static + peak + (self.gradients if self.fsdp else 0)


class LiveTensors(TorchDispatchMode):
    """Follows every tensor storage an op creates, from its creation to its release: `peak` is the most bytes
    alive at once (storages that existed before, such as parameters, are not counted). Works on any device,
    the meta device included (its storages have sizes and lifetimes, no memory)."""

    def __init__(self):
        super().__init__()
        self.live = self.peak = 0
        self.grad_live = self.grads_at_peak = 0
        self._alive: set[int] = set()
        self._grads: set[int] = set()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        # An output on the storage of an input is a view or an in-place result: nothing was allocated.
        inputs = {t.untyped_storage()._cdata for t in torch.utils._pytree.tree_leaves((args, kwargs))
                  if isinstance(t, torch.Tensor)}  # fmt: skip
        for t in torch.utils._pytree.tree_leaves(out):
            if isinstance(t, torch.Tensor) and t.untyped_storage()._cdata not in inputs:
                self._track(t.untyped_storage())
        return out

    def _track(self, storage) -> None:
        key = storage._cdata
        if key in self._alive:
            return
        n = storage.nbytes()
        self._alive.add(key)
        self.live += n
        if self.live > self.peak:
            self.peak, self.grads_at_peak = self.live, self.grad_live
        weakref.finalize(storage, self._release, key, n)

    def _release(self, key: int, n: int) -> None:
        self._alive.discard(key)
        self.live -= n
        if key in self._grads:
            self._grads.discard(key)
            self.grad_live -= n

    def mark_gradient(self, grad: torch.Tensor) -> None:
        key = grad.untyped_storage()._cdata
        if key in self._alive and key not in self._grads:
            self._grads.add(key)
            self.grad_live += grad.untyped_storage().nbytes()


class _FusedAttention(torch.autograd.Function):
    """What flash / memory-efficient attention keeps for backward: its inputs, output and log-sum-exp."""

    @staticmethod
    def forward(ctx, q, k, v, mask):
        out = q.new_empty((*q.shape[:-1], v.shape[-1]))
        lse = q.new_empty(q.shape[:-1], dtype=torch.float32)
        ctx.save_for_backward(q, k, v, out, lse, *(() if mask is None else (mask,)))
        return out

    @staticmethod
    def backward(ctx, grad):
        q, k, v = ctx.saved_tensors[:3]
        return torch.empty_like(q), torch.empty_like(k), torch.empty_like(v), None


class MetaGPU:
    """Makes a meta-device run allocate what a CUDA run allocates: with `autocast`, the fp32 inputs of linear,
    conv, einsum and attention cast to bf16 (new tensors, as autocast's casts are); attention as a fused kernel.
    Also adds up `math_extra`, the attention probabilities a math-kernel attention would save ("b h s p" per call).

    The functions are swapped in torch.nn.functional / torch for the duration (not a TorchFunctionMode), so the
    recomputation of gradient checkpointing, which runs inside backward, sees the same ops as the forward."""

    def __init__(self, autocast: bool):
        self.autocast, self.math_extra = autocast, 0
        self._saved: list[tuple[object, str, object]] = []

    def _cast(self, fn):
        def cast(x):
            return x.to(torch.bfloat16) if isinstance(x, torch.Tensor) and x.dtype == torch.float32 else x

        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            if self.autocast:
                args, kwargs = torch.utils._pytree.tree_map(cast, (args, kwargs))
            return fn(*args, **kwargs)

        return wrapper

    def _attention(self, fn):
        cast = self._cast(fn)

        @functools.wraps(fn)
        def wrapper(q, k, v, attn_mask=None, *args, **kwargs):
            if q.device.type != "meta":
                return cast(q, k, v, attn_mask, *args, **kwargs)
            if self.autocast:
                q, k, v = (x.to(torch.bfloat16) if x.dtype == torch.float32 else x for x in (q, k, v))
            if torch.is_grad_enabled() and (q.requires_grad or k.requires_grad or v.requires_grad):
                self.math_extra += q.shape[0] * q.shape[1] * q.shape[2] * k.shape[2] * q.element_size()
            return _FusedAttention.apply(q, k, v, attn_mask)

        return wrapper

    def __enter__(self):
        for owner, name in ((F, "linear"), (F, "conv2d"), (torch, "einsum")):
            self._swap(owner, name, self._cast(getattr(owner, name)))
        self._swap(F, "scaled_dot_product_attention", self._attention(F.scaled_dot_product_attention))
        return self

    def _swap(self, owner, name: str, fn) -> None:
        self._saved.append((owner, name, getattr(owner, name)))
        setattr(owner, name, fn)

    def __exit__(self, *exc) -> None:
        while self._saved:
            owner, name, fn = self._saved.pop()
            setattr(owner, name, fn)


def _bytes(tensors) -> int:
    return sum(t.numel() * t.element_size() for t in tensors)


def store_frozen(policy: torch.nn.Module, dtype: torch.dtype) -> int:
    """Frozen floating parameters stored in DTYPE (trainable ones untouched) -> the number converted."""
    n = 0
    for p in policy.parameters():
        if not p.requires_grad and p.dtype.is_floating_point and p.dtype != dtype:
            p.data = p.data.to(dtype)
            n += 1
    return n


def _meta_policy(cfg, dtype: torch.dtype, checkpointing: bool, frozen_bf16: bool = False) -> ACoTPolicy:
    with torch.device("meta"):
        policy = ACoTPolicy(cfg).to(dtype)
    if frozen_bf16:
        store_frozen(policy, torch.bfloat16)
    if checkpointing:
        enable_gradient_checkpointing(policy)
    return policy


def measure_step(
    policy: ACoTPolicy, batch: int, *, train: bool, autocast: bool = False, free_grads: bool = False
) -> tuple[LiveTensors, int]:
    """One compute_loss + backward (train) or one sample_actions on `policy`'s device (meta or real) under
    `LiveTensors`; -> (the tracker, math-attention extra bytes). free_grads: drop each gradient once accumulated
    (FSDP2 reduce-scatters and frees them unit by unit)."""
    from acot.data.synthetic import random_observation, targets_for

    device = next(policy.parameters()).device
    obs = random_observation(policy.cfg, batch, torch.Generator().manual_seed(0))
    targets = targets_for(obs, policy.cfg)
    obs, targets = obs.to(device), targets.to(device)
    live, gpu = LiveTensors(), MetaGPU(autocast)
    hooks = []
    if train:
        policy.train()
        for p in policy.parameters():
            if p.requires_grad:
                hooks.append(p.register_post_accumulate_grad_hook(_grad_hook(live, free_grads)))
    else:
        policy.eval()
    try:
        with live, gpu:
            if train:
                policy.compute_loss(obs, targets)["loss"].backward()
            else:
                policy.sample_actions(obs)
    finally:
        for h in hooks:
            h.remove()
    return live, gpu.math_extra


def _grad_hook(live: LiveTensors, free: bool):
    def hook(p: torch.Tensor) -> None:
        if free:
            p.grad = None
        else:
            live.mark_gradient(p.grad)

    return hook


def estimate_memory(preset: str, setting: MemorySetting | str, size: str = "paper", model=None) -> MemoryEstimate:
    """The memory of `setting` for model `preset` at `size` (or the ModelConfig MODEL), per GPU, built and run on
    the meta device."""
    import dataclasses

    from acot.config import make_config, with_lora

    s = SETTINGS[setting] if isinstance(setting, str) else setting
    cfg = dataclasses.replace(model or make_config(preset, size), freeze_llm=s.freeze_llm)
    if s.lora:
        cfg = with_lora(cfg, s.lora)
    b = s.micro_batch
    if not s.train:
        policy = _meta_policy(cfg, s.dtype, False)
        live, _ = measure_step(policy, b, train=False)
        weights = _bytes([*policy.parameters(), *policy.buffers()])
        return MemoryEstimate(preset, s.name, weights, 0, 0, 0, 0, live.peak, live.peak, None, None, 0)
    # One GPU / DDP: fp32 master weights under bf16 autocast. FSDP2: parameters computed in bf16, fp32 shards.
    dtype = torch.bfloat16 if s.fsdp else torch.float32
    runs = {}
    for ckpt in (False, True):
        policy = _meta_policy(cfg, dtype, ckpt, s.frozen_bf16 and not s.fsdp)
        runs[ckpt] = measure_step(policy, b, train=True, autocast=s.autocast and not s.fsdp, free_grads=s.fsdp)
    params = list(policy.parameters())
    trainable = [p for p in params if p.requires_grad]
    n_all, n_train = sum(p.numel() for p in params), sum(p.numel() for p in trainable)
    frozen_bytes = _bytes(p for p in params if not p.requires_grad)
    shard = s.world if s.fsdp else 1
    buffers = sum(x.numel() for x in policy.buffers())
    gathered = 0
    if s.fsdp:
        units = policy.transformer_layers()
        in_units = {id(p) for u in units for p in u.parameters()}
        root = sum(p.numel() for p in params if id(p) not in in_units)
        largest = max(sum(p.numel() for p in u.parameters()) for u in units)
        gathered = 2 * (root + 2 * largest)  # bf16: the root's for the whole step, one unit computing, one prefetched
    (live, extra), (live_ckpt, _) = runs[False], runs[True]
    return MemoryEstimate(
        preset,
        s.name,
        weights=4 * (n_all + buffers) // shard if s.fsdp else 4 * (n_train + buffers) + frozen_bytes,
        gradients=4 * n_train // shard,
        optimizer=8 * n_train // shard,
        ema=4 * (n_train + buffers) // shard if s.ema else 0,
        gathered=gathered,
        peak=live.peak,
        activations=live.peak - live.grads_at_peak,
        peak_ckpt=live_ckpt.peak,
        activations_ckpt=live_ckpt.peak - live_ckpt.grads_at_peak,
        math_attention_extra=extra,
        fsdp=s.fsdp,
        accumulated=s.grad_accum > 1,
        micro_batch=b,
    )


def estimates_to_json(estimates: list[MemoryEstimate], size: str) -> dict:
    import dataclasses

    return {"size": size, "estimates": [dataclasses.asdict(e) for e in estimates]}


def estimates_from_json(data: dict, where: str) -> list[MemoryEstimate]:
    """`estimates_to_json`'s output -> the estimates; a field or setting this code does not know is an error naming
    WHERE (the estimates come from another version of the estimator: rerun `acot bench memory --record`)."""
    import dataclasses

    fields = {f.name for f in dataclasses.fields(MemoryEstimate)}
    out = []
    for row in data.get("estimates", []):
        if set(row) != fields or row["setting"] not in SETTINGS:
            raise ValueError(f"{where}: an estimate with fields {sorted(set(row) ^ fields)} or an unknown setting "
                             f"{row.get('setting')!r}: rerun `acot bench memory --record {where}`")  # fmt: skip
        out.append(MemoryEstimate(**row))
    return out


def memory_table(estimates: list[MemoryEstimate]) -> str:
    """Markdown, GiB per GPU, with each setting's goal and whether the estimate meets it."""
    gib = lambda n: "-" if n is None else f"{n / GiB:.2f}"  # noqa: E731
    lines = [
        "| preset | setting | weights | gradients | optimizer | EMA | gathered (FSDP2) | activations | "
        "activations, ckpt | total | total, ckpt | goal | met |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for e in estimates:
        s = SETTINGS[e.setting]
        total, total_ckpt = e.total(False), (e.total(True) if s.train else None)
        best = min(total, total_ckpt or total)
        goal = "-" if s.goal_gib is None else f"<= {s.goal_gib:g}"
        met = "-" if s.goal_gib is None else ("yes" if best <= s.goal_gib * GiB else "no")
        if s.goal_gib is not None and s.train and met == "yes" and total > s.goal_gib * GiB:
            met = "with ckpt"
        lines.append(
            f"| {e.preset} | {s.description} | {gib(e.weights)} | {gib(e.gradients)} | {gib(e.optimizer)} | "
            f"{gib(e.ema)} | {gib(e.gathered)} | {gib(e.activations)} | {gib(e.activations_ckpt)} | {gib(total)} | "
            f"{gib(total_ckpt)} | {goal} | {met} |"
        )
    return "\n".join(lines)
