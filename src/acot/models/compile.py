"""torch.compile for an ACoTPolicy, applied from outside: nothing in the model branches on it.

Regional compilation (PyTorch's recipe for stacks of identical layers): each region is traced once with static
shapes and its graph is reused by every layer, or every Euler step, of the same shapes:

    prefix layer     each Gemma layer of the VLM prefix (the last one, K/V only, is a second graph)
    SigLIP layer     each encoder layer of the vision tower
    denoising step   `FlowDenoiser.step` of the EAR and of the head (suffix embedding, time conditioning, AGP as
                     the head's guide, the expert stack, output projection): one graph per denoiser and batch
                     size, called once per Euler step (masks, RoPE tables and AGP's guidance keys/values are
                     computed once per chunk, outside it); training compiles `forward`, which includes them
    IAR              the batched extractor over all layers
    expert layer     (training only) each layer of both experts, the unit that gradient checkpointing and FSDP2
                     wrap; whole denoisers when neither shards them

The compiled function replaces `forward` as an instance attribute, as gradient checkpointing does: nn.Module's
__call__ and its hooks (FSDP2's unshard) stay eager, and parameter names are untouched, so a state dict of a
compiled policy has exactly the keys of an eager one (no `_orig_mod.` prefixes) and checkpoints load either way.

Inference runs at fixed batch sizes (`buckets`): `BucketedSampler` pads a batch with copies of its last sample up
to the smallest bucket that holds it, so the graphs only ever see bucket shapes and never recompile in service.
On CUDA, `CUDAGraphSampler` captures the whole `sample_actions` (prefix, IAR, EAR loop, head loop) as one CUDA
graph per bucket and replays it: no kernel launches from Python at all.

Numerics: the compiled model matches eager within 1e-5 (fp32 on CPU; tests/test_compile.py). Inductor fuses the
element-wise ops (norms, RoPE, gates), which reorders float32 rounding but not the math.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable, Iterable

import torch
import torch._dynamo
from torch import nn

from acot.models.acot import ACoTPolicy
from acot.types import Observation

SampleFn = Callable[..., dict[str, torch.Tensor | None]]


def _compile(fn: Callable, *, backend: str, options: dict | None, limit: int) -> Callable:
    kw = {"options": options} if options and backend == "inductor" else {}
    if "recompile_limit" in inspect.signature(torch.compile).parameters:
        kw["recompile_limit"] = limit
    else:  # older torch: one limit for the whole process
        torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, limit)
    return torch.compile(fn, fullgraph=True, dynamic=False, backend=backend, **kw)


def inductor_options(device: torch.device | str) -> dict:
    """On CPU the generated code calls its kernels from C++ (`cpp_wrapper`): at the tiny size, where a denoising
    step is a few dozen small kernels, that halves the time spent between them (measured: 1.3 -> 0.96 ms/step)."""
    return {"cpp_wrapper": True} if torch.device(device).type == "cpu" else {}


def denoisers(policy: ACoTPolicy) -> list[nn.Module]:
    return [policy.head] + ([] if policy.ear is None else [policy.ear.denoiser])


def _wrap(modules: Iterable[nn.Module], method: str = "forward", **kw) -> int:
    n = 0
    for m in modules:
        if getattr(m, "_acot_compiled", False):
            raise RuntimeError(f"{type(m).__name__} is already compiled; compile a policy once")
        setattr(m, method, _compile(getattr(m, method), **kw))
        m._acot_compiled = True
        n += 1
    return n


def compile_for_training(
    policy: ACoTPolicy, *, per_layer: bool = False, backend: str = "inductor", options: dict | None = None
) -> int:
    """Compile the regions compute_loss runs (forward and backward, through AOTAutograd). Call after gradient
    checkpointing (its per-layer wrapper is traced as part of the region) and before FSDP2 / DDP wrap the policy.

    per_layer: expert layers one by one (required under FSDP2, which shards each expert layer); otherwise each
    denoiser (AGP included) is one region, which measured ~5% faster on CPU. -> the number of regions compiled."""
    kw = {"backend": backend, "options": options, "limit": 8}
    regions = policy.transformer_layers() if per_layer else policy.prefix_layers() + denoisers(policy)
    if policy.iar is not None:
        regions.append(policy.iar)
    return _wrap(regions, **kw)


def compile_for_inference(
    policy: ACoTPolicy,
    buckets: tuple[int, ...] = (1,),
    *,
    backend: str = "inductor",
    options: dict | None = None,
    cuda_graphs: bool | None = None,
) -> ACoTPolicy:
    """Compile the prefix layers, the SigLIP layers, the IAR and both denoising steps, and route
    `policy.sample_actions` through fixed batch buckets (CUDA: one CUDA graph per bucket; cuda_graphs=None means
    "on CUDA devices"). Weights may still be loaded in place (load_state_dict); new parameter tensors need a new
    compile, since CUDA graphs read the old ones' memory. -> the same policy, for chaining."""
    buckets = check_buckets(buckets)
    device = next(policy.parameters()).device
    if options is None:
        options = inductor_options(device)
    # Per bucket, the code objects shared by several regions hold 2 graphs each (the last prefix layer; the EAR and
    # the head denoiser); the limit leaves room for several policies in one process (benchmarks).
    kw = {"backend": backend, "options": options, "limit": 8 * len(buckets) + 8}
    _wrap([*policy.prefix_layers(), *([policy.iar] if policy.iar is not None else [])], **kw)
    _wrap(denoisers(policy), "step", **kw)  # sampling calls `step` once per Euler step (FlowDenoiser.velocity_field)
    use_graphs = device.type == "cuda" if cuda_graphs is None else cuda_graphs
    if use_graphs and device.type != "cuda":
        raise ValueError(f"CUDA graphs need a CUDA device; the policy is on {device}")
    sampler_cls = CUDAGraphSampler if use_graphs else BucketedSampler
    policy.sample_actions = sampler_cls(policy, buckets)
    return policy


def check_buckets(buckets: Iterable[int]) -> tuple[int, ...]:
    out = tuple(sorted(set(int(b) for b in buckets)))
    if not out or out[0] <= 0:
        raise ValueError(f"batch buckets must be positive integers, got {tuple(buckets)}")
    return out


def serving_buckets(max_batch: int) -> tuple[int, ...]:
    """Powers of two up to max_batch, and max_batch itself: a batch is padded by less than 2x."""
    if max_batch <= 0:
        raise ValueError(f"max_batch must be positive, got {max_batch}")
    out, b = [], 1
    while b < max_batch:
        out.append(b)
        b *= 2
    return (*out, max_batch)


# ----------------------------------------------------------------------------------------------- fixed batches
def pad_rows(x: torch.Tensor, rows: int) -> torch.Tensor:
    """ "b ..." -> "rows ...", the last row repeated (rows >= b)."""
    extra = rows - x.shape[0]
    return x if extra == 0 else torch.cat([x, x[-1:].expand(extra, *x.shape[1:])])


def pad_observation(obs: Observation, rows: int) -> Observation:
    return obs.map(functools.partial(pad_rows, rows=rows))


def slice_observation(obs: Observation, rows: slice) -> Observation:
    return obs.map(lambda x: x[rows])


class BucketedSampler:
    """`sample_actions` at fixed batch sizes. A batch of b samples runs padded to the smallest bucket >= b (with
    copies of its last sample), larger batches in slices of the largest bucket; outputs are cut back to b rows.

    Every op of the model is per sample, so padding changes no real row's result (up to the float rounding of a
    differently sized matmul). Noise the caller does not pass is drawn here, before padding, in the model's own
    order (the reference's first, then the head's), so a seeded generator gives what eager sampling gives.
    """

    def __init__(self, policy: ACoTPolicy, buckets: tuple[int, ...]):
        self.cfg = policy.cfg
        self.buckets = check_buckets(buckets)
        self._sample: SampleFn = policy.sample_actions  # the eager method (the instance attribute is this object)

    def bucket(self, b: int) -> int:
        return next((s for s in self.buckets if s >= b), self.buckets[-1])

    def _draw(self, obs: Observation, noise, ref_noise, generator):
        cfg, b, device = self.cfg, obs.batch_size, obs.tokens.device
        if cfg.use_ear and ref_noise is None:
            ref_noise = torch.randn((b, cfg.reference.horizon, cfg.action_dim), generator=generator, device=device)
        if noise is None:
            noise = torch.randn((b, cfg.head.horizon, cfg.action_dim), generator=generator, device=device)
        return noise, (ref_noise if cfg.use_ear else None)

    def __call__(
        self,
        obs: Observation,
        *,
        noise: torch.Tensor | None = None,
        ref_noise: torch.Tensor | None = None,
        num_steps: int | None = None,
        ref_num_steps: int | None = None,
        generator: torch.Generator | None = None,
        reference: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor | None]:
        noise, ref_noise = self._draw(obs, noise, ref_noise, generator)
        b, step = obs.batch_size, self.buckets[-1]
        outs = []
        for start in range(0, b, step):
            rows = slice(start, min(b, start + step))
            n = rows.stop - rows.start
            size = self.bucket(n)
            part = [None if x is None else pad_rows(x[rows], size) for x in (noise, ref_noise, reference)]
            obs_part = pad_observation(slice_observation(obs, rows), size)
            out = self._run(obs_part, *part, num_steps=num_steps, ref_num_steps=ref_num_steps)
            outs.append({k: None if v is None else v[:n] for k, v in out.items()})
        if len(outs) == 1:
            return outs[0]
        return {k: None if outs[0][k] is None else torch.cat([o[k] for o in outs]) for k in outs[0]}

    def _run(self, obs, noise, ref_noise, reference, *, num_steps, ref_num_steps):
        return self._sample(obs, noise=noise, ref_noise=ref_noise, num_steps=num_steps,
                            ref_num_steps=ref_num_steps, reference=reference)  # fmt: skip


# ----------------------------------------------------------------------------------------------- CUDA graphs
class _CapturedCall:
    """One sample_actions call recorded as a CUDA graph: static input buffers, copied into before each replay;
    outputs cloned out of the graph's own buffers (the next replay overwrites them)."""

    def __init__(self, fn: Callable[..., dict], args: dict, graph_factory: Callable | None = None, warmup: int = 2):
        self.static = {k: _clone_tree(v) for k, v in args.items()}
        if graph_factory is None:
            graph_factory = _CUDAGraph
        self.graph = graph_factory()
        # Warm-up on a side stream (compiles and autotunes, allocates) before anything is recorded.
        self.outputs = self.graph.capture(functools.partial(fn, **self.static), warmup)

    def __call__(self, args: dict) -> dict:
        for k, v in args.items():
            _copy_tree(self.static[k], v)
        self.graph.replay()
        return {k: None if v is None else v.clone() for k, v in self.outputs.items()}


class _CUDAGraph:
    pool = None  # one memory pool shared by every captured bucket

    def capture(self, fn: Callable[[], dict], warmup: int) -> dict:
        stream = torch.cuda.Stream()
        stream.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(stream):
            for _ in range(warmup):
                fn()
        torch.cuda.current_stream().wait_stream(stream)
        if _CUDAGraph.pool is None:
            _CUDAGraph.pool = torch.cuda.graph_pool_handle()
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph, pool=_CUDAGraph.pool):
            out = fn()
        return out

    def replay(self) -> None:
        self.graph.replay()


def _clone_tree(x):
    if isinstance(x, torch.Tensor):
        return x.clone()
    if isinstance(x, Observation):
        return x.map(torch.clone)
    return x


def _copy_tree(dst, src) -> None:
    if isinstance(dst, torch.Tensor) != isinstance(src, torch.Tensor):
        raise ValueError(f"a captured call's argument changed from {type(dst).__name__} to {type(src).__name__}")
    if isinstance(dst, torch.Tensor):
        dst.copy_(src)
    elif isinstance(dst, Observation):
        dst_tensors, src_tensors = dst.tensors(), src.tensors()
        if list(dst.images) != list(src.images) or len(dst_tensors) != len(src_tensors):
            raise ValueError("a captured call's observation changed its cameras or its state")
        for d, s in zip(dst_tensors, src_tensors, strict=True):
            d.copy_(s)
    elif dst != src:
        raise ValueError(f"a captured call's argument changed from {dst!r} to {src!r}")


class CUDAGraphSampler(BucketedSampler):
    """BucketedSampler whose bucket calls replay one CUDA graph each (captured at first use of the bucket and step
    counts). A call with an explicit `reference` runs uncaptured (an analysis path)."""

    def __init__(self, policy: ACoTPolicy, buckets: tuple[int, ...], graph_factory: Callable | None = None):
        super().__init__(policy, buckets)
        self.graph_factory = graph_factory
        self.graphs: dict[tuple, _CapturedCall] = {}

    def _run(self, obs, noise, ref_noise, reference, *, num_steps, ref_num_steps):
        if reference is not None:
            return super()._run(obs, noise, ref_noise, reference, num_steps=num_steps, ref_num_steps=ref_num_steps)
        key = (obs.batch_size, num_steps, ref_num_steps)
        args = {"obs": obs, "noise": noise, "ref_noise": ref_noise}
        if key not in self.graphs:
            fn = functools.partial(self._sample, num_steps=num_steps, ref_num_steps=ref_num_steps)
            self.graphs[key] = _CapturedCall(fn, args, self.graph_factory)
        return self.graphs[key](args)


def warm_up(policy: ACoTPolicy, example: Observation, buckets: Iterable[int] | None = None) -> None:
    """Run sample_actions once per bucket on `example` (one observation, repeated), so compilation and CUDA graph
    capture happen before the first real request rather than during it."""
    sampler = policy.sample_actions
    sizes = getattr(sampler, "buckets", None) if buckets is None else tuple(buckets)
    for size in sizes or (1,):
        policy.sample_actions(pad_observation(slice_observation(example, slice(0, 1)), size))


def compile_checkpoint_policy(policy, max_batch: int = 1, *, backend: str = "inductor", warm: bool = True):
    """`acot eval / serve --compile`: compile a CheckpointPolicy's model for batches of 1..max_batch (buckets:
    powers of two) and, with `warm`, compile every bucket now on a synthetic observation of the model's shapes, so
    no request pays for it. -> the same policy."""
    from acot.data.synthetic import random_observation

    buckets = serving_buckets(max_batch)
    compile_for_inference(policy.model, buckets, backend=backend)
    if warm:
        example = random_observation(policy.cfg, 1, torch.Generator().manual_seed(0)).to(policy.device)
        with torch.inference_mode():
            warm_up(policy.model, example)
    return policy
