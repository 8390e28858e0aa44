"""Every command and example in the README runs."""

import re
import shlex
from pathlib import Path

import pytest

from starfusion.cli import main

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()
CLI_LINES = re.findall(r"^\$ starfusion (.+)$", README, flags=re.M)
PY_BLOCKS = re.findall(r"```python\n(.*?)```", README, flags=re.S)


def test_readme_has_examples():
    assert CLI_LINES and PY_BLOCKS


@pytest.mark.parametrize("line", CLI_LINES)
def test_readme_cli_line(line, capsys):
    assert main(shlex.split(line)) == 0
    assert capsys.readouterr().out.strip()


@pytest.mark.parametrize("block", PY_BLOCKS)
def test_readme_python_block(block, capsys):
    exec(compile(block, "README.md", "exec"), {})
    assert capsys.readouterr().out.strip()


def test_readme_two_setup_commands_exist():
    root = Path(__file__).resolve().parents[1]
    assert "bash tools/demo.sh" in README and "bash tools/test.sh" in README
    assert (root / "tools" / "demo.sh").exists() and (root / "tools" / "test.sh").exists()
    assert "tools/test.sh" in (root / ".ci" / "run").read_text()
