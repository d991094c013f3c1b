"""The `acot` command. Thin: each verb parses its flags with tyro and calls one function of the package."""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable
from typing import Literal

import tyro

from acot.config import PRESETS


def params(size: Literal["paper", "tiny"] = "paper", presets: tuple[str, ...] = (), flops: bool = False) -> None:
    """Parameter counts of the presets (built on the meta device: no memory is allocated).

    --flops adds the FLOPs of one sample_actions call, counted on the meta device, and their ratio to the first
    preset.
    """
    from acot.sizes import params_table

    print(params_table(list(presets) or list(PRESETS), size, flops))


def presets() -> None:
    """List the model presets."""
    for name, (doc, _) in PRESETS.items():
        print(f"{name:28s} {doc}")


def demo(steps: int = 150, batch: int = 8, seed: int = 0) -> None:
    """Smoke demo: train tiny pi0.5 and tiny ACoT on synthetic data, sample, and print a results table."""
    from acot.demo import run_demo

    print(run_demo(steps=steps, batch=batch, seed=seed))


def bench_latency(
    size: Literal["paper", "tiny"] = "tiny",
    device: str = "cpu",
    dtype: Literal["float32", "bfloat16"] = "float32",
    runs: int = 20,
    warmup: int = 3,
    presets: tuple[str, ...] = (),
    compile: bool = False,
    compile_backend: str = "inductor",
    threads: int = 0,
) -> None:
    """Median sample_actions latency of baseline / +EAR / +IAR / +EAR+IAR and the ratio to the baseline.

    --compile also times each preset compiled (torch.compile by region, static shapes; on CUDA one CUDA graph
    for the whole call), right after its eager run, with the speedup and the largest difference in actions.
    --threads N sets torch's CPU threads (0: leave as is)."""
    import torch

    from acot.eval.latency import MODULE_ABLATION, latency_table, measure_latency

    if threads:
        torch.set_num_threads(threads)
    rows = measure_latency(presets or MODULE_ABLATION, size=size, device=device, dtype=getattr(torch, dtype),
                           runs=runs, warmup=warmup, compile=compile, compile_backend=compile_backend)  # fmt: skip
    print(latency_table(rows))


def bench_memory(
    size: Literal["paper", "tiny"] = "paper",
    presets: tuple[str, ...] = ("pi05", "acot_ear", "acot_iar", "acot"),
    settings: tuple[str, ...] = (),
    record: str = "",
) -> None:
    """Memory per GPU of each preset in each setting (bf16 inference; fine-tuning with the LLM frozen at batch 32
    on one GPU; full fine-tuning at batch 128 on 8 GPUs with FSDP2; LoRA at an effective batch 32 on one 24 GB
    GPU), with and without gradient checkpointing, estimated on the meta device (nothing is allocated), against
    each setting's goal. --record PATH also writes the estimates as JSON (results/memory_paper.json is the one
    docs/scale.md's table is generated from by `acot docs`)."""
    from acot.files import write_json
    from acot.training.memory import SETTINGS, estimate_memory, estimates_to_json, memory_table

    unknown = [s for s in settings if s not in SETTINGS]
    if unknown:
        raise SystemExit(f"unknown memory setting(s) {unknown}; choose from {list(SETTINGS)}")
    estimates = [estimate_memory(p, s, size) for p in presets for s in settings or SETTINGS]
    print(memory_table(estimates))
    if record:
        write_json(record, estimates_to_json(estimates, size))


def stats(
    root: str | tuple[str, ...],
    model: str = "acot",
    size: Literal["paper", "tiny"] = "tiny",
    state_key: str | tuple[str, ...] = "observation.state",
    action_key: str | tuple[str, ...] = "action",
    delta_mask: tuple[bool, ...] = (),
    norm_mode: Literal["mean_std", "quantile"] | None = None,
    pad_steps: Literal["repeat", "mask"] = "repeat",
    output: str = "",
) -> None:
    """Normalization statistics of a LeRobot dataset (state; actions after the delta transform; the EAR reference
    chunk under "coarse_actions") as JSON, with mean/std and quantiles.

    Written to OUTPUT, by default <root>/meta/acot_norm_stats.json; `acot train` reads them from there and
    normalizes in its own --data.norm-mode (default: z-score for ACoT models as the official code, quantiles for
    pi0.5). PAD_STEPS must match training's --data.pad-steps.

    --root A B ...: the statistics of the datasets' frames together (a mixture, for `acot train --data.root A B
    --norm-stats OUTPUT`; OUTPUT is then required). --state-key / --action-key take one name for all or one per
    dataset, as training's --data.state-key / --data.action-key; the file is keyed by the first dataset's names.
    """
    from pathlib import Path

    from acot.config import make_config
    from acot.data.dataset import DataConfig, compute_stats, default_stats_path

    data = DataConfig(root=root, state_key=state_key, action_key=action_key, delta_mask=delta_mask,
                      norm_mode=norm_mode, pad_steps=pad_steps)  # fmt: skip
    path = Path(output) if output else default_stats_path(data.root)
    normalizer = compute_stats(data, make_config(model, size))
    path.parent.mkdir(parents=True, exist_ok=True)
    normalizer.save(path)
    print(f"wrote {path} ({', '.join(normalizer.stats)})")


def train(args: list[str]) -> None:
    """acot train PRESET [--model NAME] [--lora llm|experts|llm,experts [--lora-rank R]] [--overrides]: presets
    mirror the paper's appendix (libero, libero_plus, vlabench, agibot_g1, agilex) plus `tiny` for the CPU
    benchmark; --model picks the model preset (default acot, as its official recipe trains it); --lora fine-tunes
    low-rank adapters as openpi's low-memory configs do (openpi's ranks unless --lora-rank, no EMA); every
    TrainConfig field is an override, the model's included (--model.head.horizon 30, --model.no-freeze-llm)."""
    from acot.training.train import TRAIN_PRESETS, TrainConfig, train_preset
    from acot.training.train import train as run_train

    presets = "\n".join(f"  {name:12s} {about}" for name, (about, _) in TRAIN_PRESETS.items())
    usage = (f"usage: acot train PRESET [--model NAME] [--lora TARGETS [--lora-rank R]] [--overrides]\n\n"
             f"train presets:\n{presets}\n\nmodel presets: {', '.join(PRESETS)}")  # fmt: skip
    if not args or args[0].startswith("-"):
        if any(a in ("-h", "--help") for a in args):
            print(usage)
            return
        raise SystemExit(f"acot train: name a train preset first\n{usage}")
    name, rest, chosen = args[0], [], {"--model": "acot", "--lora": "", "--lora-rank": None}
    it = iter(args[1:])
    for arg in it:
        flag = arg.split("=", 1)[0]
        if flag in chosen:
            chosen[flag] = arg.split("=", 1)[1] if "=" in arg else next(it, "")
        else:
            rest.append(arg)
    model, lora, rank = chosen["--model"], chosen["--lora"], chosen["--lora-rank"]
    if name not in TRAIN_PRESETS:
        raise SystemExit(f"acot train: unknown train preset {name!r}\n{usage}")
    if model not in PRESETS:
        raise SystemExit(f"acot train: unknown model preset {model!r}\n{usage}")
    if rank is not None and not rank.isdigit():
        raise SystemExit(f"acot train: --lora-rank {rank!r} is not a positive integer")
    try:
        default = train_preset(name, model, lora, None if rank is None else int(rank))
    except ValueError as e:
        raise SystemExit(f"acot train: {e}") from None
    cfg = tyro.cli(TrainConfig, default=default, args=rest, prog=f"acot train {name}")
    result = run_train(cfg)
    print(f"final loss {result['losses'][-1]:.4f}; checkpoint {result['checkpoint']}")


Simulator = Literal["metaworld", "libero"]


def collect(
    out: str = "",
    sim: Simulator = "metaworld",
    tasks: tuple[str, ...] = (),
    episodes: int = 25,
    image_size: int = 0,
    workers: int = 2,
    split: Literal["train", "eval", "heldout"] = "train",
) -> None:
    """Scripted-expert demonstrations as a LeRobot v3 dataset (resumable). Meta-World default: the quickstart
    subset reach / drawer-close / button-press-topdown (--tasks takes MT10 names); --sim libero: the
    libero_spatial pick-and-place tasks the scripted expert solves (needs the [libero] extra).
    Default OUT: data/SIM; default image size: 112 (Meta-World), 224 (LIBERO). --split heldout records
    configurations that evaluation never uses (held-out frames for `acot action-errors`; never train on them)."""
    from acot.sim.collect import CollectConfig
    from acot.sim.collect import collect as run_collect

    cfg = CollectConfig(out=out or f"data/{sim}", tasks=tasks, episodes=episodes, image_size=image_size,
                        workers=workers, sim=sim, split=split)  # fmt: skip
    print(f"wrote {run_collect(cfg)}")


Protocol = Literal["default", "acot", "openpi"]


def _eval_config(sim, tasks, episodes, replan, max_steps, workers, perturb, seed, videos, image_size, compile=False,
                 protocol: Protocol = "default", repack: dict[str, str] | None = None):  # fmt: skip
    from acot.eval.rollout import EvalConfig

    return EvalConfig(tasks=tasks, episodes=episodes, replan=replan, max_steps=max_steps, workers=workers,
                      perturb=perturb, seed=seed, videos=videos, image_size=image_size, sim=sim,
                      compile=compile, protocol="" if protocol == "default" else protocol,
                      repack=repack or {})  # fmt: skip


def evaluate(
    policy: tyro.conf.Positional[str],
    out: str = "",
    sim: Simulator = "metaworld",
    tasks: tuple[str, ...] = (),
    episodes: int = 10,
    protocol: Protocol = "default",
    replan: int = 0,
    max_steps: int = 0,
    workers: int = 2,
    perturb: str = "",
    seed: int = 0,
    videos: int = 1,
    image_size: int = 0,
    compile: bool = False,
    repack: dict[str, str] | None = None,
    execution: Literal["sync", "naive", "rtc"] = "sync",
    delay: int = 0,
    rtc_reference: Literal["", "ear_and_head", "head_only"] = "",
) -> None:
    """Roll POLICY (a checkpoint folder, or ws://host:port of `acot serve`) out; prints success per task with
    95% CIs and writes OUT (default: POLICY/eval or runs/eval) with report.md, results.json, videos, plots.
    --sim libero --tasks libero_spatial libero_object libero_goal libero_10 --episodes 50 runs the paper's LIBERO
    suites from the official initial states under --protocol acot (the default: the official ACoT-VLA client's
    episodes, which measured the paper's numbers: 3x openpi's step limits, 10 settle steps, replan every 5, numpy
    seeded with 7 once per task) or --protocol openpi (openpi's client: its step limits, otherwise the same).
    0 for --replan / --max-steps / --image-size means the protocol's / simulator's default (Meta-World: replan 5,
    200 steps, 112 px; LIBERO: replan 5, the protocol's suite limit, 224 px); an override is named in the report.
    --perturb DIM[:LEVEL] applies one robustness dimension (camera robot language light background noise
    layout; level 1-3). --compile runs a checkpoint's model compiled (torch.compile, compiled once per worker
    before its first episode). --repack SIM_KEY FRAME_KEY ... renames the simulator's keys to the ones the policy
    was trained on, e.g. for physical-intelligence/libero's: --repack observation.images.image image
    observation.images.wrist_image wrist_image observation.state state. --delay D (Meta-World) simulates inference
    taking D control steps, executed --execution sync (the robot holds still meanwhile), naive (the previous chunk
    runs on) or rtc (guided real-time chunking; --rtc-reference for a checkpoint with an EAR); see
    docs/evaluation.md."""
    from acot.eval.report import success_table
    from acot.eval.rollout import evaluate as run_eval

    cfg = _eval_config(sim, tasks, episodes, replan, max_steps, workers, perturb, seed, videos, image_size, compile,
                       protocol, repack)  # fmt: skip
    cfg = dataclasses.replace(cfg, execution=execution, delay=delay, rtc_reference=rtc_reference)
    folder = out or (f"{policy.rstrip('/')}/eval" if "://" not in policy else "runs/eval")
    result = run_eval(policy, cfg, folder)
    print(success_table(result["summary"]))
    print(f"report: {folder}/report.md")


def robustness(
    policy: tyro.conf.Positional[str],
    out: str = "",
    sim: Simulator = "metaworld",
    level: int = 2,
    tasks: tuple[str, ...] = (),
    episodes: int = 10,
    protocol: Protocol = "default",
    replan: int = 0,
    max_steps: int = 0,
    workers: int = 2,
    seed: int = 0,
    image_size: int = 0,
    repack: dict[str, str] | None = None,
) -> None:
    """All seven perturbation dimensions at LEVEL, printed as the paper's LIBERO-Plus table (resumable).
    --protocol, --replan, --max-steps and --repack as for `acot eval`."""
    from acot.eval.robustness import robustness as run_robustness
    from acot.eval.robustness import robustness_table

    cfg = _eval_config(sim, tasks, episodes, replan, max_steps, workers, "", seed, 0, image_size, False, protocol,
                       repack)  # fmt: skip
    folder = out or (f"{policy.rstrip('/')}/robustness" if "://" not in policy else "runs/robustness")
    print(robustness_table({policy: run_robustness(policy, cfg, folder, level)}))


def action_errors(checkpoints: tyro.conf.Positional[tuple[str, ...]], root: str, frames: int = 256) -> None:
    """Action error (normalized MSE) of each CHECKPOINT on ROOT's frames: the head with the EAR's reference,
    the head with the true reference (teacher forcing), and the EAR's reference itself; the last column is the
    EAR reference's RMS error per action dim, the noise_std that makes acot_ref_noise match this EAR."""
    from acot.eval.offline import action_errors as run

    print("| checkpoint | head | head, true reference | EAR reference | frames | EAR reference RMS per dim |\n"
          "|---|---|---|---|---|---|")  # fmt: skip
    for ckpt in checkpoints:
        r = run(ckpt, root, frames, per_dim=True)
        cells = [f"{r[k]:.4f}" if k in r else "-" for k in ("head", "head_true_ref", "reference")]
        rms = " ".join(f"{x:.4f}" for x in r["reference_rms"]) if "reference_rms" in r else "-"
        print(f"| {ckpt} | " + " | ".join(cells) + f" | {int(r['frames'])} | {rms} |", flush=True)


def serve(
    checkpoint: tyro.conf.Positional[str],
    host: str = "0.0.0.0",
    port: int = 8000,
    api_key: str = "",
    repack: dict[str, str] | None = None,
    device: str = "cpu",
    weights: Literal["ema", "model"] = "ema",
    max_frame_mb: float = 16.0,
    max_batch: int = 16,
    batch_wait_ms: float = 5.0,
    max_prompt_chars: int = 2000,
    log_every: int = 100,
    compile: bool = False,
    rtc_execution_horizon: int = 10,
    rtc_max_guidance_weight: float = 10.0,
    rtc_schedule: Literal["zeros", "ones", "linear", "exp"] = "linear",
    rtc_reference: Literal["ear_and_head", "head_only"] = "ear_and_head",
) -> None:
    """Serve CHECKPOINT over openpi's websocket + msgpack protocol (EMA weights, training's transforms).
    --repack IN_KEY FRAME_KEY ... renames client keys, e.g. openpi's LIBERO client against a policy trained on
    LeRobot-format LIBERO data: --repack observation/image observation.images.image
    observation/wrist_image observation.images.wrist_image observation/state observation.state.
    Requests that arrive while the model is busy run as one batch of up to --max-batch (1 = no batching),
    waiting at most --batch-wait-ms for other connected clients; a log line every --log-every requests.
    --compile compiles the model for fixed batch sizes (powers of two up to --max-batch; on CUDA one CUDA graph
    each) before the server opens, so no request waits for compilation.
    A request may carry prev_actions (the previous chunk's steps not yet executed) and inference_delay (the
    control steps that run while this chunk is computed): that chunk is sampled with guided real-time chunking,
    set by --rtc-* (acot.models.rtc.RTCConfig: the horizon it blends over, the guidance cap, the prefix schedule,
    and for EAR models whether the reference is guided too)."""
    from acot.models.rtc import RTCConfig
    from acot.policy import CheckpointPolicy
    from acot.serving.server import ServeConfig, run_server

    cfg = ServeConfig(host=host, port=port, api_key=api_key, repack=repack or {}, max_frame_mb=max_frame_mb,
                      max_batch=max_batch, batch_wait_ms=batch_wait_ms, max_prompt_chars=max_prompt_chars,
                      log_every=log_every)  # fmt: skip
    rtc = RTCConfig(execution_horizon=rtc_execution_horizon, max_guidance_weight=rtc_max_guidance_weight,
                    schedule=rtc_schedule, reference=rtc_reference)  # fmt: skip
    policy = CheckpointPolicy(checkpoint, weights=weights, device=device, rtc=rtc)
    if compile:
        from acot.models.compile import compile_checkpoint_policy

        compile_checkpoint_policy(policy, max_batch)
    run_server(policy, cfg)


def convert_dataset(src: tyro.conf.Positional[str], dst: tyro.conf.Positional[str]) -> None:
    """Rewrite the LeRobot dataset SRC (v3.0, v2.1 or v2.0) as a LeRobot v3.0 dataset DST, which must not exist:
    numbers and each frame's task exactly, image cameras losslessly, video cameras encoded again (AV1)."""
    from acot.data.convert import convert_dataset as run

    print(f"wrote {run(src, dst)}")


def export(checkpoint: tyro.conf.Positional[str], out: tyro.conf.Positional[str],
           weights: Literal["ema", "model"] = "ema", merge_lora: bool = False) -> None:  # fmt: skip
    """Write CHECKPOINT (a step folder, or a run folder: its latest) as a self-contained policy folder OUT:
    config, EMA weights as safetensors, norm stats and tokenizer. Serve or evaluate OUT like a checkpoint.
    --merge-lora: a LoRA model's factors folded into dense weights (a config without LoRA)."""
    from acot.training.export import export_policy

    print(f"wrote {export_policy(checkpoint, out, weights, merge_lora)}")


def import_(
    source: tyro.conf.Positional[str],
    out: tyro.conf.Positional[str],
    norm_stats: str,
    model: str = "pi05",
    size: Literal["paper", "tiny"] = "paper",
    cameras: dict[str, str] | None = None,
    state_key: str = "observation.state",
    action_key: str = "action",
    use_state: bool = True,
    tokenizer: str = "",
) -> None:
    """A policy folder OUT from a checkpoint trained elsewhere (openpi PyTorch or LeRobot pi0.5, e.g. pi05_libero)
    and its openpi norm_stats.json; then `acot eval OUT --sim libero` / `acot serve OUT`. --cameras MODEL_CAMERA
    FRAME_KEY ... (default: LIBERO's image and wrist_image); --tokenizer: PaliGemma's tokenizer.json."""
    from acot.training.export import import_policy

    folder = import_policy(source, out, norm_stats, model, size, cameras, state_key, action_key, use_state, tokenizer)
    print(f"wrote {folder}")


def load_report(model: str, source: tyro.conf.Positional[str], size: Literal["paper", "tiny"] = "tiny") -> None:
    """Dry run of --init-from: build MODEL at SIZE, load SOURCE, print what loaded, started fresh, or failed."""
    from acot.config import make_config
    from acot.models import ACoTPolicy
    from acot.models.weights import load_pretrained

    print(load_pretrained(ACoTPolicy(make_config(model, size)), source, strict=False).summary())


def docs(check: bool = False) -> None:
    """Rebuild the generated blocks of the docs (results tables) from the committed records; --check only says
    which pages are stale and exits 1 if any is."""
    from acot.experiments.docs import stale_pages, write_pages

    if check:
        stale = stale_pages()
        if stale:
            raise SystemExit(f"stale generated docs: {', '.join(stale)} (run `acot docs`)")
        print("generated docs are up to date")
        return
    changed = write_pages()
    print(f"rewrote {', '.join(changed)}" if changed else "generated docs are up to date")


def quickstart(args: list[str]) -> None:
    """acot quickstart [--overrides]: the main job on the embedded default (Meta-World, 2 cores, no downloads):
    collect demonstrations, train tiny pi0.5 and tiny ACoT on the same data and budget, evaluate both, and
    write a report folder. Resumable: rerun the same command after an interruption."""
    from acot.experiments.quickstart import QuickstartConfig
    from acot.experiments.quickstart import quickstart as run_quickstart

    run_quickstart(tyro.cli(QuickstartConfig, args=args, prog="acot quickstart"))


def ablate(args: list[str]) -> None:
    """acot ablate [--tables modules iar reference matched robustness] [--seeds 0 1 2] [--budget.steps N]: the
    paper's ablation tables on Meta-World with means and 95% CIs over seeds. Resumable cell by cell."""
    from acot.experiments.ablate import AblateConfig
    from acot.experiments.ablate import ablate as run_ablate

    run_ablate(tyro.cli(AblateConfig, args=args, prog="acot ablate"))


def pretrain(args: list[str]) -> None:
    """acot pretrain [--overrides]: the tiny pi0.5 base. Scripted demonstrations of the 40 MT50 tasks outside the
    evaluation set (MT10 and the quickstart's tasks held out), then tiny pi05 trained on them -> OUT/train/step_N,
    an ordinary checkpoint for --init-from (ACoT: EAR and head from its action expert, IAR/AGP fresh).
    Resumable; OUT/budget.json records the measured collection and training wall-clock."""
    from acot.experiments.pretrain import PretrainConfig
    from acot.experiments.pretrain import pretrain as run_pretrain

    run_pretrain(tyro.cli(PretrainConfig, args=args, prog="acot pretrain"))


def grid(args: list[str]) -> None:
    """acot grid {finetune,reference,robustness,lora} [--overrides]: fine-tuning comparisons on the quickstart data,
    models x {scratch, base} x {official recipe, all trainable} x seeds, evaluated on the same episode
    configurations (50 per task); success with bootstrap intervals and paired differences against the baseline;
    `reference` compares the head reference options with held-out action errors; `robustness` adds the
    seven-dimension table for the best baseline and the best ACoT; `lora` pairs LoRA on the LLM and experts with
    the official recipe's fine-tuning from the base (--base). Resumable cell by cell; --plan lists them.
    `acot grid delay [--out OUT --records DIR --no-train ...]`: the same scratch cells (pi05, acot; official recipe)
    rolled out with inference taking d control steps (--delays 0 2 4) under sync, naive and rtc execution (rtc per
    EAR reference option); success paired against sync at the same d, and the action jump at chunk switches."""
    from acot.experiments.grid import GRIDS
    from acot.experiments.grid_run import grid as run_grid

    if args[:1] == ["delay"]:
        from acot.experiments.delay import DelayConfig
        from acot.experiments.delay import delay as run_delay

        run_delay(tyro.cli(DelayConfig, args=args[1:], prog="acot grid delay"))
        return
    configs = {name: (f"grid {name!r}", cfg) for name, cfg in GRIDS.items()}
    run_grid(tyro.extras.overridable_config_cli(configs, args=args, prog="acot grid"))


COMMANDS: dict[str, Callable[..., None]] = {
    "params": params,
    "presets": presets,
    "demo": demo,
    "stats": stats,
    "convert-dataset": convert_dataset,
    "collect": collect,
    "eval": evaluate,
    "robustness": robustness,
    "action-errors": action_errors,
    "serve": serve,
    "export": export,
    "import": import_,
    "load-report": load_report,
    "docs": docs,
}
RAW: dict[str, Callable[[list[str]], None]] = {"train": train, "quickstart": quickstart, "ablate": ablate,
                                               "pretrain": pretrain, "grid": grid}  # fmt: skip
BENCH: dict[str, Callable[..., None]] = {"latency": bench_latency, "memory": bench_memory}


def _usage() -> str:
    verbs = ", ".join([*COMMANDS, *RAW, *(f"bench {b}" for b in BENCH)])
    return f"usage: acot COMMAND [--help]; commands: {verbs}"


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return
    verb, rest = argv[0], argv[1:]
    if verb in RAW:
        RAW[verb](rest)
        return
    if verb == "bench":
        if not rest or rest[0] not in BENCH:
            raise SystemExit(f"acot bench: choose one of {', '.join(BENCH)}")
        fn, rest, prog = BENCH[rest[0]], rest[1:], f"acot bench {rest[0]}"
    elif verb in COMMANDS:
        fn, prog = COMMANDS[verb], f"acot {verb}"
    else:
        raise SystemExit(f"acot: unknown command {verb!r}\n{_usage()}")
    tyro.cli(fn, args=rest, prog=prog)


if __name__ == "__main__":
    main()
