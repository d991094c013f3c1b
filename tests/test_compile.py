"""The compiled paths (acot.models.compile): no graph breaks in the hot loop, numerics equal to eager, checkpoints in
the eager format, fixed batch buckets and the CUDA-graph replay logic (exercised on CPU with a stand-in graph).

The default suite traces with Dynamo and runs the captured graphs through AOTAutograd (backend "aot_eager": the
graphs and the autograd split the real compiler gets, without generating code). Inductor itself (C++ code for
every region, ~40 s cold on 2 cores) runs in the tests marked `compile` (`make test-compile`).
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest
import torch
import torch._dynamo

from acot.config import ModelConfig, make_config
from acot.data.synthetic import random_observation, targets_for
from acot.models import ACoTPolicy
from acot.models.compile import (
    BucketedSampler,
    CUDAGraphSampler,
    compile_for_inference,
    compile_for_training,
    serving_buckets,
    warm_up,
)

TOL = {"atol": 1e-5, "rtol": 1e-5}  # compiled vs eager, fp32 (the golden tests' tolerance)


def mini(preset: str, steps: int = 2) -> ModelConfig:
    """The tiny preset cut down (2 layers, 1 SigLIP layer, 28 px images, 2+2 steps) so that compiling is quick."""
    c = make_config(preset, "tiny")
    change = dict(vision=dataclasses.replace(c.vision, depth=1, image_size=28), llm=dataclasses.replace(c.llm, depth=2),
                  head_expert=dataclasses.replace(c.head_expert, depth=2), max_token_len=8,
                  head=dataclasses.replace(c.head, num_steps=steps),
                  reference=dataclasses.replace(c.reference, num_steps=steps))  # fmt: skip
    if c.ear_expert is not None:
        change["ear_expert"] = dataclasses.replace(c.ear_expert, depth=2)
    return dataclasses.replace(c, **change)


def inputs(cfg: ModelConfig, batch: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    obs = random_observation(cfg, batch, g)
    noise = torch.randn(batch, cfg.head.horizon, cfg.action_dim, generator=g)
    ref_noise = torch.randn(batch, cfg.reference.horizon, cfg.action_dim, generator=g)
    return obs, noise, ref_noise


@pytest.fixture(autouse=True)
def _fresh_dynamo():
    torch._dynamo.reset()
    yield
    torch._dynamo.reset()


# ------------------------------------------------------------------------------------------------ graph breaks
def test_no_graph_breaks_in_the_hot_loop():
    """The whole sample_actions (prefix, IAR, EAR loop, head loop) is one graph; so are the regions compiled.
    (Every region is also compiled with fullgraph=True, which fails on any break: the pi0 path in the tests below.)"""
    cfg = mini("acot")
    policy = ACoTPolicy(cfg).eval()
    obs, noise, ref_noise = inputs(cfg, 1)
    whole = torch._dynamo.explain(policy.sample_actions)(obs, noise=noise, ref_noise=ref_noise)
    assert (whole.graph_break_count, whole.graph_count) == (0, 1), whole.break_reasons
    with torch.no_grad():
        cache = policy.backbone(obs)
        x, t = noise, torch.ones(1)
        guide = policy._guide(*((policy.ear.embed(ref_noise), None) if policy.ear else (None, None)),  # noqa: SLF001
                              policy.implicit_guidance(cache), None) if policy.agp else None  # fmt: skip
        traj = policy.head.trajectory(cache, cfg.head.horizon, state=obs.state)
        step = torch._dynamo.explain(policy.head.step)(x, t, traj, guide)
        assert step.graph_break_count == 0, step.break_reasons
        layer = policy.backbone.language_model.layers[0]
        h, mask = policy.backbone.embed(obs)
        from acot.models.backbone import prefix_masks
        from acot.models.layers import rope_tables

        positions, attn_mask, query_valid = prefix_masks(mask)
        tables = rope_tables(positions, cfg.llm.head_dim)
        prefix = torch._dynamo.explain(layer.forward)(h, tables, attn_mask, query_valid, False)
        assert prefix.graph_break_count == 0, prefix.break_reasons
    targets = targets_for(obs, cfg)
    loss = torch._dynamo.explain(policy.compute_loss)(obs, targets, noise=noise, ref_noise=ref_noise,
                                                      time=torch.full((1,), 0.3))  # fmt: skip
    assert loss.graph_break_count == 0, loss.break_reasons


# ------------------------------------------------------------------------------------------------ numerics
def _check_inference(preset: str, backend: str, batch: int = 2):
    cfg = mini(preset)
    torch.manual_seed(0)
    policy = ACoTPolicy(cfg).eval()
    obs, noise, ref_noise = inputs(cfg, batch)
    want = policy.sample_actions(obs, noise=noise, ref_noise=ref_noise)
    keys = list(policy.state_dict())
    compile_for_inference(policy, buckets=(1, 2, 4), backend=backend)
    assert list(policy.state_dict()) == keys  # no `_orig_mod.` anywhere
    got = policy.sample_actions(obs, noise=noise, ref_noise=ref_noise)
    torch.testing.assert_close(got["actions"], want["actions"], **TOL)
    if cfg.use_ear:
        torch.testing.assert_close(got["coarse_actions"], want["coarse_actions"], **TOL)
    return policy, cfg


def _check_training(preset: str, backend: str, per_layer: bool, batch: int = 2):
    cfg = mini(preset)
    torch.manual_seed(0)
    eager, compiled = ACoTPolicy(cfg), ACoTPolicy(cfg)
    compiled.load_state_dict(eager.state_dict())
    compile_for_training(compiled, per_layer=per_layer, backend=backend)
    obs, noise, ref_noise = inputs(cfg, batch)
    targets = targets_for(obs, cfg)
    t = torch.tensor([0.3, 0.8])[:batch]
    losses = []
    for policy in (eager, compiled):
        out = policy.compute_loss(obs, targets, noise=noise, ref_noise=ref_noise, time=t)
        out["loss"].backward()
        losses.append(out)
    for k in ("loss", "loss_head", "loss_ref"):
        torch.testing.assert_close(losses[1][k], losses[0][k], **TOL)
    grads = {n: p.grad for n, p in compiled.named_parameters() if p.grad is not None}
    want = {n: p.grad for n, p in eager.named_parameters() if p.grad is not None}
    assert grads.keys() == want.keys() and len(want) > 50
    for n, g in want.items():
        torch.testing.assert_close(grads[n], g, atol=1e-4, rtol=1e-4, msg=lambda m, n=n: f"{n}: {m}")


@pytest.mark.parametrize("preset", ["acot", "pi0"])
def test_compiled_sampling_equals_eager_through_aot(preset):
    _check_inference(preset, "aot_eager")


def test_compiled_training_per_layer_equals_eager_through_aot():
    """Loss and every gradient; expert layers one by one (the FSDP2 layout). Whole denoisers (the default): the
    checkpoint test below compares two training runs' losses, and the `compile` tests compare gradients."""
    _check_training("acot", "aot_eager", per_layer=True)


@pytest.mark.compile
def test_compiled_training_step_equals_eager_through_aot():
    _check_training("acot", "aot_eager", per_layer=False)


@pytest.mark.compile
@pytest.mark.parametrize("preset", ["acot", "pi05"])
def test_inductor_sampling_equals_eager(preset):
    _check_inference(preset, "inductor")


@pytest.mark.compile
def test_inductor_training_step_equals_eager():
    _check_training("acot", "inductor", per_layer=False)


def test_compiling_twice_or_with_bad_buckets_is_an_error():
    policy = ACoTPolicy(mini("pi05")).eval()
    with pytest.raises(ValueError, match="positive"):
        compile_for_inference(policy, buckets=(0, 2), backend="eager")
    compile_for_inference(policy, backend="eager")
    with pytest.raises(RuntimeError, match="already compiled"):
        compile_for_inference(policy, backend="eager")
    with pytest.raises(ValueError, match="CUDA"):
        compile_for_inference(ACoTPolicy(mini("pi05")), backend="eager", cuda_graphs=True)


# ------------------------------------------------------------------------------------------------ checkpoints
def test_checkpoints_of_a_compiled_run_are_the_eager_format(tmp_path):
    """A compiled training run writes the same files, keys and tensors as an eager one."""
    from safetensors.torch import load_file

    from acot.cli import main
    from acot.data.dataset import DataConfig
    from acot.training.train import TrainConfig, recipe_model, train
    from tests.data.helpers import write_dataset

    root = write_dataset(tmp_path / "ds", episodes=2, length=12)
    main(["stats", "--root", str(root), "--delta-mask", "True", "True", "True", "False"])
    cfg = TrainConfig(model=recipe_model("pi05"), data=DataConfig(root=str(root), delta_mask=(True, True, True, False)),
                      steps=2, batch_size=2, save_every=2, log_every=1, device="cpu", tensorboard=False)  # fmt: skip
    runs = {}
    for name, compile in (("eager", False), ("compiled", True)):
        torch._dynamo.reset()
        run = dataclasses.replace(cfg, out_dir=str(tmp_path / name), compile=compile, compile_backend="aot_eager")
        runs[name] = train(run, progress=False)
    eager, compiled = (runs[n]["checkpoint"] for n in ("eager", "compiled"))
    assert sorted(p.name for p in eager.iterdir()) == sorted(p.name for p in compiled.iterdir())
    for f in ("model.safetensors", "ema.safetensors"):
        a, b = load_file(eager / f), load_file(compiled / f)
        assert a.keys() == b.keys() and not any("_orig_mod" in k for k in b)
        for k in a:
            torch.testing.assert_close(b[k], a[k], atol=1e-5, rtol=1e-4)
    policy = ACoTPolicy(make_config("pi05", "tiny"))
    from acot.checkpoints import load_weights

    load_weights(compiled, policy, "ema")  # loads into an eager policy
    torch.testing.assert_close(torch.tensor(runs["compiled"]["losses"]), torch.tensor(runs["eager"]["losses"]), **TOL)
    # `acot eval / serve --compile`: the checkpoint's policy compiled for batches up to 4: the same replies.
    from acot.data.dataset import ACoTDataset
    from acot.models.compile import compile_checkpoint_policy
    from acot.policy import CheckpointPolicy

    plain = CheckpointPolicy(compiled, seed=3)
    fast = compile_checkpoint_policy(CheckpointPolicy(compiled, seed=3), max_batch=4, backend="aot_eager", warm=False)
    assert fast.model.sample_actions.buckets == (1, 2, 4)
    ds = ACoTDataset(cfg.data, plain.cfg, plain.normalizer, train=False)
    frames = [ds.frame(i) for i in (0, 5, 9)]
    for want, got in zip(plain.infer_batch(frames), fast.infer_batch(frames), strict=True):
        np.testing.assert_allclose(got["actions"], want["actions"], atol=1e-5, rtol=1e-5)


# ------------------------------------------------------------------------------------------------ buckets
def test_buckets_pad_and_slice_without_changing_any_row():
    cfg = mini("acot")
    policy = ACoTPolicy(cfg).eval()
    eager = policy.sample_actions
    calls = []

    def recording(obs, **kw):
        calls.append(obs.batch_size)
        return eager(obs, **kw)

    policy.sample_actions = recording
    sampler = BucketedSampler(policy, (1, 2, 4))
    obs, noise, ref_noise = inputs(cfg, 7)
    got = sampler(obs, noise=noise, ref_noise=ref_noise)
    want = eager(obs, noise=noise, ref_noise=ref_noise)
    assert calls == [4, 4]  # 7 rows: a full bucket of 4, then 3 rows padded to 4
    assert got["actions"].shape == want["actions"].shape == (7, cfg.head.horizon, cfg.action_dim)
    torch.testing.assert_close(got["actions"], want["actions"], **TOL)
    torch.testing.assert_close(got["coarse_actions"], want["coarse_actions"], **TOL)
    calls.clear()
    sampler(inputs(cfg, 3)[0])
    assert calls == [4]
    calls.clear()
    policy.sample_actions = sampler
    warm_up(policy, obs)  # what `serve --compile` does before opening the port: every bucket once
    assert calls == [1, 2, 4]


def test_buckets_draw_noise_as_eager_sampling_does():
    """Without explicit noise, a seeded generator gives the eager model's actions (noise drawn before padding)."""
    cfg = mini("acot")
    policy = ACoTPolicy(cfg).eval()
    obs = inputs(cfg, 3)[0]
    want = policy.sample_actions(obs, generator=torch.Generator().manual_seed(5))
    got = BucketedSampler(policy, (4,))(obs, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(got["actions"], want["actions"], **TOL)
    torch.testing.assert_close(got["coarse_actions"], want["coarse_actions"], **TOL)


def test_serving_buckets():
    assert serving_buckets(1) == (1,)
    assert serving_buckets(16) == (1, 2, 4, 8, 16)
    assert serving_buckets(12) == (1, 2, 4, 8, 12)
    with pytest.raises(ValueError):
        serving_buckets(0)


class FakeGraph:
    """Stands in for torch.cuda.CUDAGraph on CPU: capture runs the call once and keeps its outputs as the graph's
    buffers; replay recomputes them in place from the static inputs, as a CUDA graph replay does."""

    captures = 0

    def capture(self, fn, warmup):
        FakeGraph.captures += 1
        for _ in range(warmup):
            fn()
        self.fn, self.out = fn, fn()
        return self.out

    def replay(self):
        for k, v in self.fn().items():
            if v is not None:
                self.out[k].copy_(v)


def test_cuda_graph_sampler_replays_static_buffers():
    cfg = mini("acot")
    policy = ACoTPolicy(cfg).eval()
    sampler = CUDAGraphSampler(policy, (1, 2), graph_factory=FakeGraph)
    FakeGraph.captures = 0
    results = []
    for seed in (0, 1, 2):
        obs, noise, ref_noise = inputs(cfg, 2, seed)
        got = sampler(obs, noise=noise, ref_noise=ref_noise)
        want = policy.sample_actions(obs, noise=noise, ref_noise=ref_noise)
        torch.testing.assert_close(got["actions"], want["actions"], **TOL)
        torch.testing.assert_close(got["coarse_actions"], want["coarse_actions"], **TOL)
        results.append(got["actions"])
    assert FakeGraph.captures == 1  # one graph for bucket 2, replayed with new inputs
    assert not torch.equal(results[0], results[1])  # outputs are copies: a later replay did not overwrite them
    sampler(inputs(cfg, 1)[0], noise=inputs(cfg, 1)[1], ref_noise=inputs(cfg, 1)[2])
    assert FakeGraph.captures == 2  # bucket 1 is its own graph
    with pytest.raises(ValueError, match="changed"):  # a captured call's Python arguments are part of the graph
        functools.partial(sampler.graphs[(2, None, None)], {"obs": inputs(cfg, 2)[0], "noise": None,
                                                           "ref_noise": inputs(cfg, 2)[2]})()  # fmt: skip
    obs, noise, ref_noise = inputs(cfg, 2)
    with_state = dataclasses.replace(obs, state=torch.zeros(2, cfg.action_dim) if obs.state is None else None)
    with pytest.raises(ValueError, match="changed its cameras or its state"):  # the captured buffers no longer fit
        sampler.graphs[(2, None, None)]({"obs": with_state, "noise": noise, "ref_noise": ref_noise})
