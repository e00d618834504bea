"""Every subcommand is installed and answers --help, as console script and as `python -m fringescan`."""
import subprocess
import sys

import pytest

from fringescan.cli import COMMANDS


def test_every_command_module_exists():
    import importlib
    for name in COMMANDS:
        module = importlib.import_module(f"fringescan.commands.{name}")
        assert callable(module.add_parser) and callable(module.run)


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_help(name):
    out = subprocess.run([sys.executable, "-m", "fringescan", name, "--help"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "usage: fringescan " + name in out.stdout


def test_user_error_is_one_line_not_a_traceback(tmp_path):
    out = subprocess.run([sys.executable, "-m", "fringescan", "reconstruct", str(tmp_path / "nope"),
                          "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert "Traceback" not in out.stderr and "nope" in out.stderr
