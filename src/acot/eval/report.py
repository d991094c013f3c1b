"""Evaluation artifacts: results.json, report.md, MP4s of the cameras, and plots of the EAR's reference
trajectory against the executed actions (the "action chain of thought" made visible)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from acot.data.video import encode_video

ACTION_NAMES = ("dx", "dy", "dz", "gripper")


def success_table(summary: dict, title: str = "") -> str:
    """Markdown: one row per task and the overall row, rate with its Wilson 95% interval."""
    lines = [f"### {title}", ""] if title else []
    lines += ["| task | success | 95% CI | episodes | mean length | latency (median) |", "|---|---|---|---|---|---|"]
    rows = [*summary["tasks"].items(), ("**overall**", summary["overall"])]
    for task, s in rows:
        lo, hi = s["ci95"]
        rate, count = f"{100 * s['success_rate']:.1f}%", f"{s['successes']}/{s['episodes']}"
        lines.append(f"| {task} | {rate} | {100 * lo:.0f}-{100 * hi:.0f}% | {count} | {s['mean_length']:.0f} | "
                     f"{s['latency_ms_median']:.1f} ms |")  # fmt: skip
    return "\n".join(lines) + "\n"


def protocol_text(p: dict) -> str:
    """A report's account of its episode protocol (EvalConfig.protocol_record): one markdown paragraph."""
    source = f" ({p['source']})" if p.get("source") else ""
    override = p.get("max_steps_override", 0)
    limits = ", ".join(f"{s} {n}" for s, n in p["step_limits"].items())
    runs = ", ".join(f"{s} {n}" for s, n in p["steps_run"].items())
    steps = f"at most {runs} policy steps"
    if override:
        steps += f" (--max-steps {override} overrides the protocol's {limits})"
    elif runs != limits:
        steps += f" (the protocol's {limits}, capped by the env's horizon of {p['horizon']} steps with settling)"
    replan = f" (--replan overrides the protocol's {p['protocol_replan_steps']})"
    replan = "" if p["replan_source"] == "protocol" else replan
    settle = f"{p['settle_steps']} settle steps (no-op actions, not counted), then " if p["settle_steps"] else ""
    return (
        f"Protocol {p['name']}{source}: {settle}{steps}; replan every {p['replan_steps']} steps{replan}; env "
        f"seed: {p['env_seed']}; initial states: {p['initial_states']}.\n"
    )


def plot_reference(recording: dict, path: Path, title: str) -> None:
    """Executed actions over time (lines) and, at every re-plan, the EAR reference chunk (dots, every
    `shift` steps ahead) and the head's chunk (thin lines)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    executed = recording["executed"]
    dims = min(executed.shape[1], len(ACTION_NAMES))
    fig, axes = plt.subplots(dims, 1, figsize=(8, 1.8 * dims), sharex=True)
    for d, ax in enumerate(np.atleast_1d(axes)):
        ax.plot(np.arange(len(executed)), executed[:, d], color="black", lw=1.5, label="executed")
        for i, chunk in enumerate(recording["chunks"]):
            t0 = chunk["step"]
            head = np.asarray(chunk["actions"])
            ax.plot(t0 + np.arange(len(head)), head[:, d], color="tab:blue", lw=0.6, alpha=0.6,
                    label="head chunk" if i == 0 else None)  # fmt: skip
            ref = np.asarray(chunk["coarse_actions"])
            if ref.size:
                steps = t0 + recording["ref_shift"] * np.arange(len(ref))
                ax.scatter(steps, ref[:, d], s=5, color="tab:red", alpha=0.6,
                           label="EAR reference" if i == 0 else None)  # fmt: skip
        ax.set_ylabel(ACTION_NAMES[d])
    np.atleast_1d(axes)[0].legend(loc="upper right", fontsize=7)
    np.atleast_1d(axes)[0].set_title(title, fontsize=9)
    np.atleast_1d(axes)[-1].set_xlabel("step")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_report(out: dict, folder: Path, fps: int = 20) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "videos").mkdir(exist_ok=True)
    (folder / "plots").mkdir(exist_ok=True)
    lines = ["# Evaluation report", "", success_table(out["summary"]), ""]
    cfg = out["config"]
    if "protocol" in out:
        lines.append(protocol_text(out["protocol"]))
    lines.append(f"Perturbation: {cfg['perturb'] or 'none'}, seed {cfg['seed']}. Evaluation configurations come "
                 "from a different benchmark seed than the training demonstrations (unseen).\n")  # fmt: skip
    for r in out["episodes"]:
        rec = r.get("recording")
        if rec is None:
            continue
        name = f"{r['task'].replace('/', '_')}_ep{r['episode']:03d}"  # LIBERO tasks are SUITE/INDEX
        encode_video(folder / "videos" / f"{name}.mp4", rec["video"], fps)
        plot_reference(rec, folder / "plots" / f"{name}.png", f"{r['task']} episode {r['episode']}: "
                       f"{'success' if r['success'] else 'failure'} in {r['length']} steps")  # fmt: skip
        lines.append(f"- {name}: {'success' if r['success'] else 'failure'}, {r['length']} steps - "
                     f"[video](videos/{name}.mp4), ![reference](plots/{name}.png)")  # fmt: skip
    (folder / "report.md").write_text("\n".join(lines) + "\n")
    episodes = [{k: v for k, v in r.items() if k != "recording"} for r in out["episodes"]]
    (folder / "results.json").write_text(json.dumps({**out, "episodes": episodes}, indent=2))
