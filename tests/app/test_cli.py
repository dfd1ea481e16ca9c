"""The command line: every subcommand builds its parser, and bad settings fail clearly."""

from __future__ import annotations

import subprocess
import sys

import pytest

from cram_teleop.cli import SUBCOMMANDS, build_parser, main


def test_top_level_help_lists_every_subcommand(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for name in SUBCOMMANDS:
        assert name in out


@pytest.mark.parametrize("name", sorted(SUBCOMMANDS))
def test_each_subcommand_parses_its_help(name, capsys):
    with pytest.raises(SystemExit) as exc:
        main([name, "--help"])
    assert exc.value.code == 0
    assert "usage:" in capsys.readouterr().out


def test_serve_refuses_a_public_interface_without_a_token():
    r = subprocess.run(
        [sys.executable, "-m", "cram_teleop.cli", "serve", "--host", "0.0.0.0", "--headless"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    assert "--token" in r.stdout + r.stderr


def test_unknown_flag_is_an_error():
    parser = build_parser("controller")
    with pytest.raises(SystemExit):
        parser.parse_args(["controller", "--rate", "500"])
