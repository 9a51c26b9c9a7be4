"""The public API at ``import slicejax``: every name resolves, importing it loads no JAX,
and the README's example runs."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import slicejax as sj

README = Path(__file__).resolve().parents[1] / "README.md"


def test_every_public_name_resolves_once():
    for name in sj.__all__:
        assert getattr(sj, name) is not None, name
    assert len(set(sj.__all__)) == len(sj.__all__)
    assert set(sj.__all__) <= set(dir(sj))


def test_import_slicejax_loads_no_jax():
    code = "import sys, slicejax; print('jax' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_the_readme_python_example_runs(capsys):
    text = README.read_text()
    block = re.search(r"```python\n(.*?)```", text, re.S)
    assert block, "README has a ```python example"
    code = block.group(1)
    assert "import slicejax as sj" in code
    exec(compile(code, "README.md", "exec"), {})
    out = capsys.readouterr().out
    m = re.search(r"MRE ([0-9.]+) %", out)
    assert m and 0 < float(m.group(1)) < 100
