"""docs/usage.md is what ``python -m launch.usage`` generates from docs/usage.in.md and the parsers now, so the
reference cannot drift from the options in the code; and the README stays a short page that links to it."""

from __future__ import annotations

import re
import subprocess
import sys
from dataclasses import fields
from pathlib import Path

from launch import usage
from launch.run.config import RunConfig

ROOT = Path(__file__).resolve().parents[1]


def test_the_committed_usage_page_is_what_the_code_generates():
    assert usage.OUTPUT.read_text() == usage.render(usage.TEMPLATE.read_text()), \
        "docs/usage.md is out of date: run python -m launch.usage"


def test_the_check_fails_when_an_option_is_not_in_the_page(tmp_path, monkeypatch):
    stale = tmp_path / "usage.md"
    stale.write_text(usage.OUTPUT.read_text().replace("| `--checkpoint-minutes CHECKPOINT_MINUTES` |", "| `--x` |", 1))
    monkeypatch.setattr(usage, "OUTPUT", stale)
    assert usage.main(["--check"]) == 1
    stale.write_text(usage.render(usage.TEMPLATE.read_text()))
    assert usage.main(["--check"]) == 0


def test_every_option_of_every_command_is_in_the_page():
    """Each flag the parsers know appears in the command's section, with its help text."""
    page = usage.OUTPUT.read_text()
    for path in ("sweep", "grid", "report", "run", "replay", "scale", "show", "bench env", "bench sweep",
                 "bench run", "bench grid"):
        parser = usage.command_parser(path)
        section = usage.options_markdown(path)
        assert section in page, path
        for action in parser._actions:
            for flag in action.option_strings:
                if flag.startswith("--") and flag != "--help":
                    assert f"`{flag}" in section, (path, flag)
    assert "`--tensorboard DIR`" in usage.options_markdown("sweep")
    episodes = next(f for f in fields(RunConfig) if f.name == "episodes").default
    assert f"| `--episodes EPISODES` | training episodes (default: {episodes}) |" in usage.options_markdown("run")


def test_the_readme_is_short_and_its_links_and_the_usage_pages_resolve():
    assert len((ROOT / "README.md").read_text().splitlines()) <= 150
    for page in (ROOT / "README.md", usage.OUTPUT):
        for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", page.read_text()):
            if not target.startswith("http"):
                assert (page.parent / target).exists(), (page.name, target)


def test_the_module_writes_the_page(tmp_path, monkeypatch):
    out = tmp_path / "usage.md"
    r = subprocess.run([sys.executable, "-c", "import sys; from pathlib import Path; from launch import usage; "
                        f"usage.OUTPUT = Path({str(out)!r}); sys.exit(usage.main([]))"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert out.read_text() == usage.OUTPUT.read_text()
