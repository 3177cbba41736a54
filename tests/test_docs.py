"""Docs that run: every fenced block in README.md and docs/*.md is `bash`, `python` or `text`.

- bash and python blocks run here, on small data, unless the line above the block says
  `<!-- not run: REASON: why -->`; REASON is one of REASONS and the block must bear it out (a
  cluster address, a GPU, `make`, a usage synopsis with [optional] parts, ...).
- bash blocks run their `datagen` commands in process, in one folder per block holding the inputs
  the docs name (catalog.csv, my-panos/, pano.jpg); SMALL's options are appended to each command
  (the last value of an option wins), so the command and every option the docs give are parsed and
  run, only on fewer, smaller views.
- every datagen line of every bash block, run or not, names a real command and real options.
- python blocks are exec'd in such a folder, with `data` a small rendered and paired dataset;
  PY_SMALL's replacements (each must occur) shrink the model and images.
"""
from __future__ import annotations

import re
import shlex
import shutil
import sys
from pathlib import Path

import pytest
from typer.main import get_command
from typer.testing import CliRunner

from conftest import sample_panorama_files
from datagen.cli import app

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
FENCE = re.compile(r"^```(.*?)\n(.*?)^```[ \t]*$", re.M | re.S)
MARK = re.compile(r"<!-- not run: ([\w-]+): (\S.*?) -->[ \t]*\n*\Z")
# a not-run block's reason -> what in the block must bear it out
REASONS = {
    "make": r"(^|[#:] *)make \w",                        # sets up .venv and runs the whole demo / suite
    "synopsis": r"\[--",                                 # usage forms with [optional] parts
    "cluster": r"ray://|minio|\$RAY_ADDRESS",            # a cluster or server this machine has not
    "gpu": r"\bcuda\b|nccl|torchrun|bench/gpu\.sh",      # needs CUDA
    "credentials": r"=\.\.\.",                           # placeholders for secrets
    "full-size": r"^datagen run ",                       # a preset's full-size pipeline: no size option
}
SMALL = {
    "render": ["--views-per-pano", "8", "--size", "64", "--workers", "1", "--overwrite"],
    "pair": ["--workers", "1", "--overwrite"],
    "synth": ["--width", "256", "--workers", "1", "--overwrite"],
    "train": ["--steps", "2", "--image-size", "64", "--width", "0.125", "--batch-size", "4", "--workers", "0",
              "--overwrite"],
    "eval": ["--batch-size", "8", "--workers", "0"],
}
PY_SMALL = {"image_size=128": "image_size=64", "batch_size=20": "batch_size=4", "num_workers=4": "num_workers=0", "width=1.0": "width=0.125",
            "epochs)": "1)"}
COMMAND = get_command(app)


def blocks():
    for doc in DOCS:
        text = doc.read_text()
        for m in FENCE.finditer(text):
            line = text.count("\n", 0, m.start()) + 1
            mark = MARK.search(text, 0, m.start())
            mark = mark.groups() if mark and mark.end() == m.start() else None
            yield f"{doc.relative_to(ROOT)}:{line}", m.group(1).strip(), m.group(2), mark


BLOCKS = list(blocks())
RUN = [b for b in BLOCKS if b[1] in ("bash", "python") and b[3] is None]


def commands(code: str) -> list[list[str]]:
    """The datagen commands of a bash block (continuations joined, also a synopsis's indented
    `[--option]` lines, comments dropped, && split)."""
    out = []
    code = re.sub(r"\n[ \t]+(?=\[)", " ", code.replace("\\\n", " "))
    for line in code.splitlines():
        words = shlex.split(line, comments=True)
        while words:
            cut = words.index("&&") if "&&" in words else len(words)
            out.append(words[:cut])
            words = words[cut + 1:]
    return out


def test_every_block_has_a_language_and_every_mark_a_true_reason():
    assert len(BLOCKS) >= 15 and RUN  # the parser found the docs' blocks
    for where, lang, code, mark in BLOCKS:
        assert lang in ("bash", "python", "text"), f"{where}: fence language {lang!r}"
        if mark:
            reason, why = mark
            assert lang != "text", f"{where}: a text block is never run; no mark needed"
            assert reason in REASONS, f"{where}: unknown reason {reason!r}"
            assert re.search(REASONS[reason], code, re.M), f"{where}: {reason!r} is not borne out by the block"


def test_every_datagen_line_names_real_commands_and_options():
    for where, lang, code, mark in BLOCKS:
        if lang != "bash":
            continue
        for words in commands(code):
            if "datagen" not in words[0]:
                continue
            group, args = COMMAND, words[1:]
            while hasattr(group, "commands"):  # a group (typer may bring its own click)
                assert args and args[0] in group.commands, f"{where}: {' '.join(words)}: no such command"
                group, args = group.commands[args[0]], args[1:]
            known = {o for p in group.params for o in p.opts + p.secondary_opts}
            for w in args:
                name = w.strip("[]|").split("=")[0]
                if name.startswith("--"):
                    assert name in known, f"{where}: {' '.join(words[:2])} has no option {name}"


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """What the docs' commands read: catalog.csv (three sample panoramas 2 m apart, one scene
    each), my-panos/ (the same three) and pano.jpg."""
    d = tmp_path_factory.mktemp("doc-inputs")
    files = sample_panorama_files()[:3]
    (d / "my-panos").mkdir()
    rows = ["pano_id,path,scene_id,x_m,y_m,z_m"]
    for i, f in enumerate(files):
        shutil.copy(f, d / "my-panos" / f.name)
        rows.append(f"{f.stem},my-panos/{f.name},{f.stem},{2.0 * i},0,0")
    (d / "catalog.csv").write_text("\n".join(rows) + "\n")
    shutil.copy(files[0], d / "pano.jpg")
    return d


@pytest.fixture(scope="module")
def small_data(inputs):
    from datagen.pairs.stage import pair_dataset
    from datagen.views.render import render_dataset
    data = inputs / "data"
    render_dataset(inputs / "catalog.csv", data, views_per_pano=4, size=64, workers=1, progress=False)
    pair_dataset(data, test_scenes=sample_panorama_files()[2].stem, test_pairs=10, workers=1, progress=False)
    return data


@pytest.mark.parametrize("block", RUN, ids=[b[0] for b in RUN])
def test_block_runs(block, inputs, small_data, tmp_path, monkeypatch):
    where, lang, code, _ = block
    work = tmp_path / "work"
    shutil.copytree(inputs, work)
    monkeypatch.chdir(work)
    if lang == "python":
        for old, new in PY_SMALL.items():
            code = code.replace(old, new)
        exec(compile(code, where, "exec"), {"__name__": "__docs__"})
        return
    runner = CliRunner()
    for words in commands(code):
        assert words[0] == "datagen", f"{where}: only datagen commands run here: {' '.join(words)}"
        args = words[1:] + SMALL.get(words[1], [])
        r = runner.invoke(app, args, catch_exceptions=False)
        assert r.exit_code == 0, f"{where}: datagen {' '.join(args)}\n{r.output}"


def test_py_small_replacements_all_apply():
    """Each replacement shrinks something a python block really says (or it is stale)."""
    code = "".join(c for _, lang, c, mark in RUN if lang == "python")
    for old in PY_SMALL:
        assert old in code, f"no python block has {old!r}"


def test_every_mutant_has_a_recorded_verdict():
    """docs/reliability.md's table has one row per mutant bench/mutants.py defines, with a verdict."""
    import importlib.util
    spec = importlib.util.spec_from_file_location("bench_mutants", ROOT / "bench" / "mutants.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up
    try:
        spec.loader.exec_module(mod)
    finally:
        del sys.modules[spec.name]
    rows = {}
    for line in (ROOT / "docs" / "reliability.md").read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 5 and cells[2] in ("KILLED", "EQUIVALENT", "SURVIVED"):
            assert cells[0] not in rows, f"two rows for mutant {cells[0]}"
            rows[cells[0]] = cells[2]
    names = [m.name for m in mod.MUTANTS]
    assert len(names) == len(set(names))
    missing = [n for n in names if n not in rows]
    assert not missing, f"mutants without a verdict in docs/reliability.md: {missing}"
    assert not [n for n in rows if n not in names], "rows for mutants bench/mutants.py no longer defines"
    assert "SURVIVED" not in rows.values()
