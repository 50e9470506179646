"""What a new user meets first: the main job's closing lines and plots, ``kth report`` on a run dir,
``--version``, progress lines, ``--out`` checks, docs/usage.md's recipe for reading the metrics, messages.png."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from env_server.mnt_core import Outcome
from launch.cli import main as kth
from launch.run.config import ConfigError, RunConfig
from launch.run.progress import Progress
from protocol import messages as m

ROOT = Path(__file__).resolve().parent.parent


# ----------------------------------------------------------------------------- progress lines
def _progress_lines(total: int, capsys, initial: int = 0) -> list[int]:
    bar = Progress(total, enabled=True, initial=initial)  # stderr is captured: not a terminal, so lines
    assert bar.bar is None
    for e in range(initial, total):
        bar.update(m.Progress(e, 30, np.full(3, Outcome.TARGET if e % 2 else Outcome.MINE), 30 * (e + 1), 1.0))
    return [int(x) for x in re.findall(r"episode (\d+)/", capsys.readouterr().err)]


@pytest.mark.parametrize("total,want", [
    (1000, [100, 200, 300, 400, 500, 600, 700, 800, 900, 1000]),  # not 301 (float drift)
    (10, list(range(1, 11))),  # episode 3 is not skipped
    (1500, [150, 300, 450, 600, 750, 900, 1050, 1200, 1350, 1500]),
    (7, [1, 2, 3, 4, 5, 6, 7]),  # fewer than 10 episodes: one line each
    (15, [2, 3, 5, 6, 8, 9, 11, 12, 14, 15]),  # ceil(k * 15 / 10)
])
def test_progress_lines_fall_on_exact_tenths(total, want, capsys):
    assert _progress_lines(total, capsys) == want


def test_progress_lines_of_a_resumed_run_go_on_at_the_next_tenth(capsys):
    assert _progress_lines(1000, capsys, initial=300) == [400, 500, 600, 700, 800, 900, 1000]


# ----------------------------------------------------------------------------- small CLI items
def test_version(capsys):
    with pytest.raises(SystemExit) as exc:
        kth(["--version"])
    assert exc.value.code == 0
    assert re.fullmatch(r"kth \d+\.\d+\.\d+\S* \(python 3\.\d+\.\d+, torch \S+, eclipse-zenoh \S+\)\n",
                        capsys.readouterr().out)


def test_run_out_into_a_non_empty_dir_without_a_run_is_refused(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("my own file")
    code = kth(["run", "--method", "idqn", "--episodes", "2", "--out", str(out), "--no-progress"])
    assert code == 2 and "is not empty and holds no run" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]  # nothing written, no process started
    RunConfig(method="idqn", episodes=2, out=out, force=True).validate()  # --force lets it through
    with pytest.raises(ConfigError, match="not empty"):
        RunConfig(method="idqn", episodes=2, out=out).validate()
    RunConfig(method="idqn", episodes=2, out=tmp_path / "new").validate()  # a new or empty dir is fine


# ----------------------------------------------------------------------------- a tiny sweep: the usage recipe, plots
@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tiny-sweep") / "sw"
    assert kth(["sweep", "--scenario", "3a5m", "--methods", "idqn,metl-es", "--seeds", "2", "--episodes", "8",
                "--block", "4", "--no-progress", "--workers", "1", "--out", str(out)]) == 0
    return out


def _usage_recipe() -> str:
    """docs/usage.md's Python block that reads ``metrics.parquet``."""
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "docs" / "usage.md").read_text(), re.S)
    recipe = [b for b in blocks if "metrics.parquet" in b]
    assert len(recipe) == 1, "docs/usage.md has one recipe for reading metrics.parquet"
    return recipe[0]


@pytest.mark.slow
def test_the_usage_pages_recipe_runs_with_the_dependencies_alone(tiny_sweep):
    recipe = _usage_recipe()
    assert "pandas" not in recipe  # not a dependency of kth
    code = recipe.replace("runs/3a5m", str(tiny_sweep))
    # a pandas installed by hand is hidden, as on a fresh install (pyarrow asks for it and takes the no)
    blocker = ("import sys\nclass NoPandas:\n    def find_spec(self, name, path=None, target=None):\n"
               "        if name.split('.')[0] == 'pandas':\n            raise ModuleNotFoundError(name)\n"
               "sys.meta_path.insert(0, NoPandas())\n")
    r = subprocess.run([sys.executable, "-I", "-c", blocker + code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "idqn" in r.stdout and "metl-es" in r.stdout


@pytest.mark.slow
def test_messages_png_keeps_a_method_that_sends_nothing(tiny_sweep, tmp_path):
    import pyarrow.parquet as pq

    from launch.sweep import plots

    shown = plots.plot_sweep(pq.read_table(tiny_sweep / "metrics.parquet"), tmp_path, "test")
    msgs = shown["messages.png"]
    assert msgs["labels"] == ["idqn (none)", "metl-es"]  # idqn sends no message and is still there
    assert msgs["yscale"] == "symlog" and msgs["ylim"][0] <= 0.0  # its line at 0 is inside the axis
    assert shown["success.png"]["labels"] == ["idqn", "metl-es"]
    assert (tmp_path / "messages.png").stat().st_size > 0


@pytest.mark.slow
def test_a_curve_says_whether_it_has_an_interval(tiny_sweep, tmp_path):
    """Two seeds: a 95 % CI band per method. One seed (as a kth run): no band, and the axis says so. Both in one
    figure (kth report --plots of a sweep and a run): bands for the curves that have them, and the axis says that."""
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    from launch.sweep import plots

    table = pq.read_table(tiny_sweep / "metrics.parquet")
    two = plots.plot_sweep(table, tmp_path, "test")["success.png"]
    assert (two["ylabel"], two["bands"]) == ("success rate (per block, 95 % CI)", 2)
    one_seed = table.filter(pc.equal(table["seed"], 0))
    one = plots.plot_sweep(one_seed, tmp_path, "test")
    assert (one["success.png"]["ylabel"], one["success.png"]["bands"]) == ("success rate (per block, one seed, no "
                                                                           "interval)", 0)
    assert one["messages.png"]["ylabel"] == "transfer messages per episode (one seed, no interval)"
    mixed = pa.concat_tables([table.filter(pc.equal(table["method"], "idqn")),
                              one_seed.filter(pc.equal(one_seed["method"], "metl-es"))])
    shown = plots.plot_sweep(mixed, tmp_path, "test")["success.png"]
    assert (shown["ylabel"], shown["bands"]) == ("success rate (per block, 95 % CI with 2+ seeds)", 1)


@pytest.mark.slow
def test_report_footer_has_no_python_lists(tiny_sweep, capsys):
    assert kth(["report", str(tiny_sweep), "--no-paper"]) == 0
    footer = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("Mean ± sample std"))
    assert footer.endswith("Seeds: 2; episodes: 8.") and "[" not in footer


# ----------------------------------------------------------------------------- a real kth run
@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("small-run") / "run"
    r = subprocess.run([sys.executable, "-m", "launch", "run", "--method", "metl-es", "--episodes", "4", "--block",
                        "2", "--out", str(out), "--no-progress"],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return out, r.stderr


@pytest.mark.slow
def test_a_run_ends_with_its_blocks_plots_and_the_next_commands(small_run):
    out, err = small_run
    assert (out / "success.png").stat().st_size > 0 and (out / "messages.png").stat().st_size > 0
    lines = err.splitlines()
    blocks = next(x for x in lines if "success per block of 2 episodes" in x)
    ep = np.load(out / "episodes.npz")["outcomes"]
    first, last = (ep[:2] == Outcome.TARGET).mean(), (ep[2:] == Outcome.TARGET).mean()
    assert f"first (episodes 0-1) {first:.3f}, last (episodes 2-3) {last:.3f}" in blocks
    after = lines[lines.index("next:") + 1:]
    assert [x.split()[:2] for x in after] == [["kth", "replay"]] * 3 + [["kth", "scale"], ["kth", "sweep"]]
    assert f"kth replay {out} --episode 3" in err
    sweep = next(x for x in after if x.split()[1] == "sweep")
    assert "--scenario 3a5m --episodes 4 --seed 0" in sweep


@pytest.mark.slow
def test_report_reads_a_run_dir(small_run, capsys):
    out, _ = small_run
    assert kth(["report", str(out)]) == 0
    text = capsys.readouterr().out
    ep = np.load(out / "episodes.npz")["outcomes"]
    row = next(x for x in text.splitlines() if x.startswith("| metl-es |"))
    assert f"{100 * (ep == Outcome.TARGET).mean():.2f} % ± 0.00" in row and "77.09 %" in row  # the paper's beside it
    assert next(x for x in text.splitlines() if x.startswith("Mean ± sample std")).endswith("Seeds: 1; episodes: 4.")
    assert kth(["report", str(out), "--plots", str(out.parent / "plots")]) == 0  # a run dir's curves too
    assert (out.parent / "plots" / "success.png").stat().st_size > 0
    summary = json.loads((out / "summary.json").read_text())
    failed = out.parent / "failed"
    failed.mkdir()
    (failed / "summary.json").write_text(json.dumps(summary | {"ok": False, "failure": "agent_1 died"}))
    assert kth(["report", str(failed)]) == 2
    assert "did not finish (agent_1 died)" in capsys.readouterr().err
