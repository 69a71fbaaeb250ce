"""The Python snippets of README.md and docs/ name only what the module has (`odgpu.NAME`)."""

import re
from pathlib import Path

import odgpu

ROOT = Path(__file__).resolve().parents[2]


def python_blocks(text):
    return re.findall(r"```python\n(.*?)```", text, re.S)


def test_every_odgpu_name_in_a_python_snippet_exists():
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    names = set()
    for page in pages:
        for block in python_blocks(page.read_text()):
            names |= set(re.findall(r"\bodgpu\.([A-Za-z_]\w*)", block))
    assert {"Model", "stereo", "project", "metrics"} <= names, names
    missing = sorted(n for n in names if not hasattr(odgpu, n))
    assert not missing, f"the docs' Python snippets name odgpu.{missing}, which the module lacks"
