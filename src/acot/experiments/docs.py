"""The generated parts of the docs: blocks between markers, rebuilt from the committed records by `acot docs`.

A block starts with a line `<!-- generated: NAME (acot docs) -->` and ends with `<!-- end generated -->`; what lies
between is NAME's output and nothing else, so a number in a page cannot drift from its record. `acot docs --check`
(and the test suite) fails when a page differs from what its records give.
"""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path

import numpy as np

from acot.eval.stats import holm, mean_interval, p_text, paired_over_seeds
from acot.experiments.records import RecordError, read_record, record_path
from acot.experiments.tables import llm_label, pct_interval, rms_text

ROOT = Path(__file__).resolve().parents[3]
RECORDS = Path("results/research")
GLANCE_MODELS = ("pi05", "acot_ear", "acot_iar", "acot")  # the baseline first
GLANCE_SEEDS = (0, 1, 2)
# What may differ between the records of one comparison: what the cells are.
_CELL_FIELDS = {"model", "init", "seed", "freeze_llm", "base"}


def _cell_rates(records: Path, model: str, init: str, frozen: bool) -> tuple[list[float], dict]:
    """Per-seed overall success of one row -> (rates, the key of its first record)."""
    rates, key = [], None
    for seed in GLANCE_SEEDS:
        folder = f"{model}-{init}-{'llm_frozen' if frozen else 'llm_trained'}_seed{seed}"
        record = read_record(record_path(records, folder))
        if record is None:
            raise RecordError(f"{record_path(records, folder)}: missing; the results table needs every seed's record")
        rates.append(float(np.mean([bool(s) for _, _, s in record["outcomes"]])))
        key = key or record["key"]
    return rates, key


def glance(root: Path = ROOT) -> str:
    """The results at a glance: the paper's module rows against pi0.5 on the quickstart data, from scratch and
    from the committed base, with both recipes (LLM frozen as the official code, or everything trainable); seed
    level: each seed's success over its 150 episodes, paired by seed, Holm-adjusted across the table's rows."""
    records = root / RECORDS
    rows, keys = [], []
    for init in ("scratch", "base"):
        base_rates, key = _cell_rates(records, "pi05", init, False)
        rows.append(("pi05", init, "trained", base_rates, None))
        keys.append(key)
        for frozen in (True, False):
            for model in GLANCE_MODELS[1:]:
                rates, key = _cell_rates(records, model, init, frozen)
                rows.append(
                    (model, init, "frozen" if frozen else "trained", rates, paired_over_seeds(rates, base_rates))
                )
                keys.append(key)
    common = {k: v for k, v in keys[0].items() if k not in _CELL_FIELDS}
    for key in keys[1:]:
        other = {k: v for k, v in key.items() if k not in _CELL_FIELDS}
        if other != common:
            differ = sorted(k for k in set(other) | set(common) if other.get(k) != common.get(k))
            raise RecordError(f"the results table compares records made under other settings ({differ})")
    adjusted = holm([r[4]["p"] if r[4] else None for r in rows])
    episodes = common["episodes"]
    lines = [
        f"Success (%) on {', '.join(episodes['tasks'])}, {episodes['episodes']} evaluation episodes per task, "
        f"{common['budget']['steps']} training steps, seeds {list(GLANCE_SEEDS)}: mean over seeds with a Student-t "
        "95% interval; the difference to pi0.5 is paired by seed (t-test over seeds, p Holm-adjusted across the "
        f"{sum(r[4] is not None for r in rows)} comparisons). Records: `results/research/`.",
        "",
        "| model | start | LLM | success [95% CI] | vs pi05, paired over seeds [95% CI] | p | Holm p |",
        "|---|---|---|---|---|---|---|",
    ]
    for (model, init, llm, rates, versus), p_holm in zip(rows, adjusted, strict=True):
        m, lo, hi = mean_interval(rates)
        cells = [model, init, llm, f"{100 * m:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"]
        if versus is None:
            cells += ["-", "-", "-"]
        else:
            lo, hi = versus["ci95"]
            cells += [f"{100 * versus['mean']:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]", f"{versus['p']:.2g}",
                      f"{p_holm:.2g}"]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    named = [(f"{model} ({init}, LLM {llm})", versus["p"], p_holm) for (model, init, llm, _, versus), p_holm
             in zip(rows, adjusted, strict=True) if versus is not None]  # fmt: skip
    after = [name for name, _, p_holm in named if p_holm < 0.05]
    before = [name for name, p, _ in named if p < 0.05]
    lines += ["", f"p < 0.05 after Holm's adjustment: {', '.join(after) or 'none'}; before it: "
              f"{', '.join(before) or 'none'}."]  # fmt: skip
    return "\n".join(lines)


MEMORY_RECORD = Path("results/memory_paper.json")


def memory(root: Path = ROOT) -> str:
    """The paper-size memory table of `acot bench memory --record results/memory_paper.json`."""
    from acot.files import read_json
    from acot.training.memory import estimates_from_json, memory_table

    path = root / MEMORY_RECORD
    data = read_json(path, RecordError, f"missing: run `acot bench memory --size paper --record {MEMORY_RECORD}`")
    return memory_table(estimates_from_json(data, str(MEMORY_RECORD)))


REPORTS = RECORDS / "reports"


def _llm(row: dict) -> str:
    return llm_label(row["model"], row["recipe"])


def _seed_difference(s: dict) -> str:
    """A paired-over-seeds difference in percent with its interval; the mean alone where one seed gives no test."""
    return pct_interval(s, signed=True) if s.get("p") is not None else f"{100 * s['mean']:+.1f}"


def _lora_lines(rows: list[dict]) -> list[str]:
    """A report's LoRA-minus-official rows (tables.lora_effect's numbers) at the seed level, the pooled difference,
    McNemar's p and the cost columns beside them; no rows: no lines."""
    if not rows:
        return []
    lines = ["", "LoRA minus the official recipe's fine-tuning (samples/s: the budget's samples over the row's "
             "training wall-clock, its seeds' mean; peak: the estimated memory of its training step):", "",
             "| model | start | LoRA - official over seeds [95% CI] | p | Holm p | pooled [95% CI] | McNemar p "
             "| samples/s, LoRA / official | est. peak MiB, LoRA / official |",
             "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        s = r["seeds"]
        (rate_a, rate_b), (peak_a, peak_b) = r["samples_per_s"], r["peak_mib"]
        cells = [r["model"], r["init"], _seed_difference(s), p_text(s.get("p")), p_text(s.get("p_holm")),
                 pct_interval(r["difference"], signed=True), p_text(r["mcnemar"]["p"]), f"{rate_a:.1f} / {rate_b:.1f}",
                 f"{peak_a:.0f} / {peak_b:.0f}"]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def reports(root: Path = ROOT) -> str:
    """Every committed grid report (results/research/reports/NAME.json, rebuilt from the records by the commands
    on the research page), one table each at the seed level: each row's success (mean over seeds, Student-t 95%
    interval), its paired difference to the report's baseline over seeds with p and the Holm-adjusted p of the
    report's family, then the pooled difference (seeds and configurations) and McNemar's p beside it."""
    from acot.files import read_json

    folder = root / REPORTS
    names = sorted(p.stem for p in folder.glob("*.json"))
    if not names:
        raise RecordError(f"{REPORTS}: no reports")
    lines = []
    for name in names:
        numbers = read_json(folder / f"{name}.json", RecordError)
        rows, seen = [], set()
        for row in numbers.get("rows", []):
            same = (row["model"], row["init"], _llm(row))
            if same not in seen:  # a training listed under two recipes (pi0.5 trains its LLM in each)
                seen.add(same)
                rows.append(row)
        if not rows:
            raise RecordError(f"{REPORTS / name}.json: no rows")
        baselines = sorted({r["model"] for r in rows if "vs_baseline" not in r})
        seeds = numbers["seeds"]
        lines += [f"**{name}** ([report](reports/{name}.md); seeds {seeds}, {numbers['configs']} configurations; "
                  f"baseline {', '.join(baselines)})", "",
                  "| model | start | LLM | success over seeds [95% CI] | vs baseline over seeds [95% CI] | p | Holm p "
                  "| pooled vs baseline [95% CI] | McNemar p |",
                  "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for r in rows:
            m, lo, hi = mean_interval(r["per_seed"])
            cells = [
                r["model"],
                r["init"],
                _llm(r),
                f"{100 * m:.1f}" + (f" [{100 * lo:.1f}, {100 * hi:.1f}]" if len(r["per_seed"]) > 1 else ""),
            ]
            s = r.get("vs_baseline_seeds")
            if s is None:
                cells += ["-", "-", "-"]
            else:
                cells += [_seed_difference(s), p_text(s.get("p")), p_text(s.get("p_holm"))]
            pooled = r.get("vs_baseline")
            if pooled is None:
                cells += ["-", "-"]
            else:
                cells += [pct_interval(pooled, signed=True), p_text(r["mcnemar"]["p"])]
            lines.append("| " + " | ".join(cells) + " |")
        lines += _lora_lines(numbers.get("lora_effect", []))
        errors = numbers.get("action_errors", [])
        labels = {(r["model"], r["init"], r["recipe"]): _llm(r) for r in numbers["rows"]}
        if errors:
            lines += [
                "",
                "Action errors (normalized MSE in each model's own normalization, mean over seeds; head, "
                "head given the true reference, the EAR's reference; frames: the fingerprint of the data they were "
                "read from):",
                "",
                "| model | start | LLM | head | head, true reference | EAR reference | EAR reference RMS per dim "
                "| frames |",
                "|---|---|---|---|---|---|---|---|",
            ]
            for e in errors:
                cells = [f"{e[k]:.4f}" if k in e else "-" for k in ("head", "head_true_ref", "reference")]
                cells += [rms_text(e.get("reference_rms", [])), e.get("frames", "-")]
                llm = labels[(e["model"], e["init"], e["recipe"])]
                lines.append(f"| {e['model']} | {e['init']} | {llm} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines).rstrip()


def delay(root: Path = ROOT) -> str:
    """The inference-delay table (acot grid delay) from the committed records in results/research/delay."""
    from acot.experiments.delay import delay_block

    return delay_block(root / RECORDS / "delay", shown=f"{RECORDS}/delay")


GENERATORS: dict[str, Callable[[Path], str]] = {"glance": glance, "memory": memory, "reports": reports,
                                                "delay": delay}  # fmt: skip
# the pages that hold generated blocks
PAGES = ("README.md", "docs/scale.md", "docs/evaluation.md", "results/research/README.md")
_BLOCK = re.compile(r"(<!-- generated: (\w+) \(acot docs\) -->\n)(.*?)(<!-- end generated -->)", re.DOTALL)


def render(text: str, root: Path = ROOT) -> str:
    """TEXT with every generated block rebuilt; an unknown block name is an error."""

    def fill(match: re.Match) -> str:
        name = match.group(2)
        if name not in GENERATORS:
            raise ValueError(f"unknown generated block {name!r}; known: {', '.join(GENERATORS)}")
        return f"{match.group(1)}{GENERATORS[name](root)}\n{match.group(4)}"

    return _BLOCK.sub(fill, text)


def stale_pages(root: Path = ROOT) -> list[str]:
    """The pages whose generated blocks differ from what the records give."""
    return [page for page in PAGES if render((root / page).read_text(), root) != (root / page).read_text()]


def write_pages(root: Path = ROOT) -> list[str]:
    """Rebuild every page's generated blocks -> the pages that changed (each written whole, then renamed)."""
    changed = []
    for page in PAGES:
        path = root / page
        text = path.read_text()
        new = render(text, root)
        if new != text:
            tmp = path.with_name(path.name + ".tmp")
            tmp.write_text(new)
            tmp.replace(path)
            changed.append(page)
    return changed
