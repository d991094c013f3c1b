import pytest

from acot.cli import main


def test_params_prints_the_efficiency_table(capsys):
    main(["params", "--presets", "pi05", "acot"])
    out = capsys.readouterr().out
    assert "| pi05 |" in out and "| acot |" in out and "3.35B" in out


def test_unknown_command_is_an_error():
    with pytest.raises(SystemExit, match="unknown command"):
        main(["trian"])
