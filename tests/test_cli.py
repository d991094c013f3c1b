import pytest

from acot.cli import main


def test_params_prints_the_efficiency_table(capsys):
    main(["params", "--presets", "pi05", "acot"])
    out = capsys.readouterr().out
    assert "| pi05 |" in out and "| acot |" in out and "3.35B" in out


def test_unknown_command_is_an_error():
    with pytest.raises(SystemExit, match="unknown command"):
        main(["trian"])


def _flag_help(argv: list[str], capsys) -> dict[str, str]:
    """`acot ARGV --help` (tyro's boxed layout) -> {flag: its help text without the default}."""
    import contextlib
    import re

    with contextlib.suppress(SystemExit):
        main([*argv, "--help"])
    entries: dict[str, str] = {}
    flag = None
    for line in capsys.readouterr().out.splitlines():
        body = line.strip().strip("│").strip()
        if not body or body[0] in "╭╰─":
            continue
        if body.startswith("-"):
            flag, *text = re.split(r"\s{2,}", body, maxsplit=1)
            entries[flag] = text[0] if text else ""
        elif flag is not None and line.startswith("│" + " " * 10):  # the wrapped rest of the help column
            entries[flag] += " " + body
    return {k: re.sub(r"\s*\((default: .*|required)\)$", "", v).strip() for k, v in entries.items()}


COMMANDS_WITH_FLAGS = [["train", "tiny"], ["quickstart"], ["ablate"], ["pretrain"], ["grid", "finetune"], ["eval"],
                      ["serve"], ["collect"], ["stats"], ["import"], ["bench", "latency"]]  # fmt: skip


@pytest.mark.parametrize("argv", COMMANDS_WITH_FLAGS)
def test_every_flag_has_its_own_help(argv, capsys, monkeypatch):
    """tyro takes a field's help from the comment above it, and an uncommented field inherits the comment above
    the previous one: `--data.state-key` once showed the `cameras` text. No two flags may share a help text."""
    monkeypatch.setenv("COLUMNS", "200")
    helps = _flag_help(argv, capsys)
    assert len(helps) > 3, helps
    owners: dict[str, list[str]] = {}
    for flag, text in helps.items():
        if text:
            owners.setdefault(text, []).append(flag)
    assert {t: f for t, f in owners.items() if len(f) > 1} == {}


def test_serve_passes_its_rtc_settings_to_the_policy(monkeypatch):
    import acot.policy
    import acot.serving.server
    from acot.models.rtc import RTCConfig

    made = {}

    class Policy:
        def __init__(self, checkpoint, weights, device, rtc):
            made.update(checkpoint=checkpoint, rtc=rtc)

    monkeypatch.setattr(acot.policy, "CheckpointPolicy", Policy)
    monkeypatch.setattr(acot.serving.server, "run_server", lambda policy, cfg: made.update(port=cfg.port))
    main(["serve", "runs/x", "--port", "9", "--rtc-schedule", "exp", "--rtc-execution-horizon", "6",
          "--rtc-reference", "head_only"])  # fmt: skip
    assert made == {"checkpoint": "runs/x", "port": 9,
                    "rtc": RTCConfig(execution_horizon=6, schedule="exp", reference="head_only")}  # fmt: skip
    with pytest.raises(ValueError, match="execution_horizon=0 must be >= 1"):
        main(["serve", "runs/x", "--rtc-execution-horizon", "0"])
