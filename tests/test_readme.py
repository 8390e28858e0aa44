"""Every command and example in the README runs, in order, in a scratch folder."""

import re
import shlex
from pathlib import Path

import pytest

from starfusion.cli import main

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
CLI_LINES = re.findall(r"^\$ starfusion (.+)$", README, flags=re.M)
PY_BLOCKS = re.findall(r"```python\n(.*?)```", README, flags=re.S)


def test_readme_has_examples():
    assert len(CLI_LINES) >= 5 and PY_BLOCKS


@pytest.mark.slow
def test_readme_cli_lines_in_order(tmp_path, monkeypatch, capsys):
    # later lines use what earlier ones wrote (the demo's frames), as a reader would
    monkeypatch.chdir(tmp_path)
    for line in CLI_LINES:
        assert main(shlex.split(line)) == 0, line
        out = capsys.readouterr().out
        assert out.strip(), line
        if line == "demo":  # its three parts: frames fixed, the sample flight fused, the reduction's cases
            assert "USNO, Washington DC" in out and "beyond IERS table" in out and "smoothed" in out


@pytest.mark.slow
def test_readme_python_blocks(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    for block in PY_BLOCKS:
        exec(compile(block, "README.md", "exec"), {})
        assert capsys.readouterr().out.strip()


def test_readme_two_setup_commands_exist():
    assert "bash tools/demo.sh" in README and "bash tools/test.sh" in README
    assert (ROOT / "tools" / "demo.sh").exists() and (ROOT / "tools" / "test.sh").exists()
    assert "tools/test.sh" in (ROOT / ".ci" / "run").read_text()
