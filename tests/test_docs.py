"""Every command the README and docs/ show is run here, in a short mode, so a documented command
that no longer works fails the tests.

Shell commands (```bash blocks, one per line) run with the default logger and a short-mode
suffix (``steps=5`` for a run, ``--steps 5`` for the comparison, ``--smoke`` for the benchmark, …)
into temporary directories; ``scripts/run.py`` and ``scripts/pretrain.py`` lines run as
subprocesses through Hydra's command line exactly as written plus the suffix. Python blocks
(```python) run as they are, each in its own process. Commands that need a plugin or a GPU this
machine lacks, and the set-up lines (pip, pytest, tensorboard), are listed as skipped with the
reason.
"""

from __future__ import annotations

import importlib.util
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

TINY_PRETRAIN = [
    "pretrain.batch=4",
    "pretrain.steps=20",
    "pretrain.fit_samples=32",
    "pretrain.fit_iterations=2",
    "pretrain.validate_batch=2",
    "pretrain.validate_steps=10",
]


def blocks(lang: str) -> list[tuple[str, int, str]]:
    """``(page, index, text)`` of every fenced block of ``lang`` on the pages."""
    out = []
    for page in PAGES:
        for i, text in enumerate(re.findall(rf"```{lang}\n(.*?)```", page.read_text(), re.S)):
            out.append((str(page.relative_to(ROOT)), i, text))
    return out


def shell_commands() -> list[tuple[str, str]]:
    cmds = []
    for page, _, text in blocks("bash"):
        for line in text.splitlines():
            line = line.split("  #")[0].strip()  # a comment after two spaces explains the line
            if line and not line.startswith("#"):
                cmds.append((page, line))
    return cmds


def skip_reason(cmd: str) -> str | None:
    if cmd.startswith(("pip ", "python3 -m venv", "python -m pytest", "tensorboard ")):
        return "set-up or an external tool (CI runs the set-up and the tests themselves)"
    if "submitit" in cmd and importlib.util.find_spec("hydra_plugins.hydra_submitit_launcher") is None:
        return "needs the slurm extra (hydra-submitit-launcher)"
    if "launcher=slurm" in cmd:
        return "needs a SLURM cluster"
    if "launcher=ray" in cmd and importlib.util.find_spec("hydra_plugins.hydra_ray_launcher") is None:
        return "needs the ray extra, in its own environment"
    if "device=cuda" in cmd or "--device cuda" in cmd:
        import torch

        if not torch.cuda.is_available():
            return "needs a CUDA device"
    if re.search(r"<[^>]+>", cmd) and not cmd.startswith("python scripts/report.py"):
        return "a placeholder to fill in (<…>)"
    return None


def _without_out(rest: list[str]) -> list[str]:
    """``rest`` without an ``--out PATH`` pair (the docs' outputs are not written by the tests)."""
    if "--out" not in rest:
        return rest
    i = rest.index("--out")
    return rest[:i] + rest[i + 2 :]


def short(cmd: str, tmp: Path) -> list[str]:
    """The command with its short-mode suffix and temporary outputs, as argv (env prefix split off)."""
    env_prefix = []
    argv = shlex.split(cmd.replace("$PWD", str(ROOT)))
    while argv and re.match(r"^[A-Z_]+=", argv[0]):
        env_prefix.append(argv.pop(0))
    assert argv[0] in ("python", "python3"), f"a documented command should start with python: {cmd}"
    script = argv[1]
    if script == "scripts/scale_checkpoint.py":  # a tiny fit in (not a "warm = cold"), a temporary file out
        src = argv[2]
        if not (ROOT / src).exists():
            src = str(tiny_checkpoint(plant_of_checkpoint("", src, argv), fitted=True))
        return [
            *env_prefix,
            sys.executable,
            script,
            src,
            *_without_out(argv[3:]),
            "--out",
            str(tmp / "scaled.pt"),
        ]
    rest = [stand_in_checkpoints(a, argv) for a in argv[2:]]
    if script == "scripts/run.py":
        multirun = "-m" in rest or "--multirun" in rest
        if not any(a.startswith("resume=") for a in rest):
            rest += ["steps=5"]
        key = "hydra.sweep.dir" if multirun else "hydra.run.dir"
        resumed = not multirun and any(a.startswith("resume=") for a in rest)  # writes into its own
        if not resumed and not any(a.startswith(key) for a in rest):
            rest += [f"{key}={tmp / 'out'}"]
    elif script == "scripts/pretrain.py":
        rest += [*TINY_PRETRAIN, f"hydra.run.dir={tmp / 'out'}"]
    elif script == "scripts/compare.py":
        rest = [a for a in rest if a != "--reuse"] + ["--steps", "5", "--out", str(tmp / "out")]
    elif script in ("scripts/bench.py", "scripts/bench_autodiff.py"):  # toy sizes, the same threads
        threads = rest[rest.index("--threads") : rest.index("--threads") + 2] if "--threads" in rest else []
        rest = ["--smoke", "--out", str(tmp / "out"), *threads]
    elif script == "scripts/bench_ab.py":  # two blocks of two steps each
        rest = [a for a in rest if a != "--out"] + ["--blocks", "2", "--block-steps", "2", "--warmup", "1"]
    elif script == "scripts/stress.py":
        rest += [
            "--batch",
            "2",
            "--levels",
            "1",
            "--min-hold",
            "5",
            "--hold-factor",
            "0.01",
            "--out",
            str(tmp / "out"),
        ]
    elif script == "scripts/soak.py":
        rest = [a for a in rest if a not in ("--save-state",)] + [
            "--steps",
            "200",
            "--batch",
            "2",
            "--chunk",
            "100",
        ]
        rest += ["--out", str(tmp / "out")]
    elif script == "scripts/feature_gap.py":  # toy sizes
        rest += ["--plants", "cstr", "--neurons", "2", "--batch", "4", "--steps", "30", "--fit-samples", "64"]
    elif script == "scripts/warmstart_compare.py":
        rest = [*rest, "--steps", "20", "--pretrain", *TINY_PRETRAIN]
        rest = _without_out(rest)
    elif script == "scripts/cold_spread.py":  # the documented sizes, 20 steps a run
        rest = [*rest, "--steps", "20"]
        rest = _without_out(rest)
    elif script == "scripts/report.py":  # reports need finished runs: a small one of this session
        flags = [a for a in rest if a in ("--aims", "--no-figures")]
        rest = [str(finished_runs()), "--out", str(tmp / "out"), *flags]
    return [*env_prefix, sys.executable, script, *rest]


PLANTS = {"tts": "three_tank", "vdv": "van_de_vusse", "cstr": "cstr"}
_CHECKPOINTS: dict[tuple[str, bool], Path] = {}


def stand_in_checkpoints(arg: str, argv: list[str]) -> str:
    """``arg`` with a checkpoint path the docs make with an earlier command (``controller.init=P``,
    ``--checkpoint plant=P``) replaced, when ``P`` does not exist, by a tiny pretraining's
    checkpoint of the same plant (made once per session): each command runs on its own here."""
    m = re.fullmatch(r"(controller\.init=|[a-z_]+=)?(\S+\.pt)", arg)
    if m is None or (ROOT / m.group(2)).exists():
        return arg
    prefix = m.group(1) or ""
    return prefix + str(tiny_checkpoint(plant_of_checkpoint(prefix, m.group(2), argv)))


def plant_of_checkpoint(prefix: str, path: str, argv: list[str]) -> str:
    """The plant of the checkpoint ``path`` (given as ``prefix`` + ``path``, the prefix ``NAME=``
    or empty) of a documented command ``argv``: the prefix's name, a plant named in the path, or
    the command's ``plant=``/``experiment=``."""
    names = set(PLANTS.values())
    plant = prefix[:-1] if prefix[:-1] in names else None
    plant = plant or next((n for n in names if n in path), None)
    for a in argv:
        if plant is None and a.startswith("plant="):
            plant = a.split("=", 1)[1]
        if plant is None and a.startswith("experiment="):
            plant = PLANTS[a.split("=", 1)[1].split("_")[0]]
    assert plant is not None, f"which plant's checkpoint is {prefix}{path}?"
    return plant


def tiny_checkpoint(plant: str, fitted: bool = False) -> Path:
    """A tiny pretraining's checkpoint of ``plant`` (made once per session); ``fitted``: the fit
    kept without the selection (``pretrain.validate_batch=0``), which at these sizes would keep
    the cold start's weights ("warm start = cold start")."""
    if (plant, fitted) not in _CHECKPOINTS:
        import tempfile

        out = Path(tempfile.mkdtemp(prefix=f"rknn_docs_ckpt_{plant}_"))
        sizes = [
            a if not (fitted and a.startswith("pretrain.validate_batch=")) else "pretrain.validate_batch=0"
            for a in TINY_PRETRAIN
        ]
        cmd = [sys.executable, "scripts/pretrain.py", f"plant={plant}", *sizes, "logger=none"]
        subprocess.run([*cmd, f"hydra.run.dir={out}"], cwd=ROOT, check=True, capture_output=True, timeout=600)
        _CHECKPOINTS[plant, fitted] = out / "controller.pt"
    return _CHECKPOINTS[plant, fitted]


_RUNS: list[Path] = []


def finished_runs() -> Path:
    """A directory with two short finished runs (made once per session) for the report commands."""
    if not _RUNS:
        import tempfile

        from rknn_torch.app.compose import compose_config
        from rknn_torch.app.runner import run

        base = Path(tempfile.mkdtemp(prefix="rknn_docs_runs_"))
        for name in ("tts_nominal_staircase", "tts_uncertain"):
            run(compose_config([f"experiment={name}", "steps=5", "logger=none"]), base / name, quiet=True)
        _RUNS.append(base)
    return _RUNS[0]


def _slow_command(page: str, cmd: str) -> bool:
    """docs/'s commands, and the README's multirun sweep (six jobs even in the short mode, about
    25 s: a fifth of the README's commands' time in the default run)."""
    return page != "README.md" or cmd.startswith("python scripts/run.py -m ")


COMMANDS = [
    pytest.param(
        page, cmd, marks=pytest.mark.slow if _slow_command(page, cmd) else (), id=f"{page}: {cmd[:70]}"
    )
    for page, cmd in shell_commands()
]
"""The README's commands run by default, but for its sweep; docs/'s (dozens, a few seconds each)
and the sweep are marked slow and run by CI (``.ci/run``: ``python -m pytest -m slow
tests/test_docs.py``). So are docs/'s Python blocks (``PYTHON``)."""


@pytest.mark.parametrize(("page", "cmd"), COMMANDS)
def test_a_documented_shell_command_runs(page, cmd, tmp_path):
    why = skip_reason(cmd)
    if why:
        pytest.skip(why)
    argv = short(cmd, tmp_path)
    env = dict(os.environ)
    while argv and "=" in argv[0] and not argv[0].startswith(("/", sys.executable)):
        k, v = argv.pop(0).split("=", 1)
        env[k] = v if k != "PYTHONPATH" else f"{ROOT / v}{os.pathsep}{env.get('PYTHONPATH', '')}"
    res = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=600, env=env)
    assert res.returncode == 0, f"{page}: `{cmd}` failed ({res.returncode})\n{res.stderr[-3000:]}"
    assert "Traceback" not in res.stderr, res.stderr[-3000:]


PYTHON = [
    pytest.param(page, i, code, marks=() if page == "README.md" else pytest.mark.slow, id=f"{page}#{i}")
    for page, i, code in blocks("python")
]
"""The README's Python blocks run by default, docs/'s (15, 2–20 s each) with the slow tests (CI runs them)."""


@pytest.mark.parametrize(("page", "i", "code"), PYTHON)
def test_a_documented_python_block_runs(page, i, code, tmp_path):
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, f"{page}, python block {i} failed\n{res.stderr[-3000:]}"
